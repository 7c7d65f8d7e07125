from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType


def load_fakes() -> ModuleType:
    name = "piezo_hil_test_fakes"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("hil_fakes.py"))
        assert spec and spec.loader
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


import pytest  # noqa: E402


@pytest.fixture
def fakes() -> ModuleType:
    """The fake bridge, recorder and small real jobs (tests/service/hil_fakes.py)."""
    return load_fakes()
