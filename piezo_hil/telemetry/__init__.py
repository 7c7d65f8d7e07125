"""Telemetry: one publisher, MCAP and Rerun sinks, replay and reports.

``Publisher``, ``Recorder``, ``NullRecorder`` and ``RunSummary`` are imported here; the sinks,
the reader and the report load on first use (Rerun and matplotlib are slow to import).
"""

from __future__ import annotations

from typing import Any

from piezo_hil.telemetry.publisher import Event, NullRecorder, Publisher, Recorder, RunInfo, RunSummary

_LAZY = {
    "McapSink": "piezo_hil.telemetry.mcap_sink",
    "RerunSink": "piezo_hil.telemetry.rerun_sink",
    "load_run": "piezo_hil.telemetry.replay",
    "RunData": "piezo_hil.telemetry.replay",
    "replay_to_rerun": "piezo_hil.telemetry.replay",
    "render_report": "piezo_hil.telemetry.report",
}

__all__ = ["Event", "NullRecorder", "Publisher", "Recorder", "RunInfo", "RunSummary", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'piezo_hil.telemetry' has no attribute {name!r}")
