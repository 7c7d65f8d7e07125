"""The recorder a procedure writes to: the telemetry's, or one that records nothing.

Procedures take ``rec=None`` (docs/architecture.md, Telemetry) and call only
``event`` and ``block`` on it; ``NullRecorder`` has the same methods and does nothing.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class RecorderLike(Protocol):
    def block(self, t_s: np.ndarray, u_v: np.ndarray, y_um: np.ndarray, y_true_um: np.ndarray | None = None,
              yd_um: np.ndarray | None = None, *args: Any, **kwargs: Any) -> None: ...
    def event(self, kind: str, message: str, **fields: Any) -> None: ...


from piezo_hil.telemetry import NullRecorder  # the one NullRecorder of the project


def recorder(rec: Any) -> Any:
    """rec, or a NullRecorder when rec is None."""
    return NullRecorder() if rec is None else rec
