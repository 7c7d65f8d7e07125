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
