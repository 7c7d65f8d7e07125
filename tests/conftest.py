"""Suite-wide settings: deterministic property tests, headless plotting, no analytics."""

from __future__ import annotations

import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("RERUN_STRICT", "1")
os.environ["CI"] = os.environ.get("CI", "1")  # rerun-sdk: no analytics when CI is set

from hypothesis import HealthCheck, settings  # noqa: E402

# Property tests are seeded: the same examples on every run and on every machine.
settings.register_profile(
    "piezo-hil",
    derandomize=True,
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("piezo-hil")


import importlib.util  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from types import ModuleType  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture
def fakes() -> ModuleType:
    """The fake bridge, recorder and small real jobs of the CLI and service tests
    (tests/service/hil_fakes.py), loaded once under one module name."""
    name = "piezo_hil_test_fakes"
    if name not in sys.modules:
        path = Path(__file__).parent / "service" / "hil_fakes.py"
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec and spec.loader
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]
