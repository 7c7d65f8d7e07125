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


try:  # the telemetry package's own, when it is there
    from piezo_hil.telemetry.publisher import NullRecorder  # type: ignore[import-not-found,unused-ignore]
except ImportError:  # pragma: no cover - depends on which parts are merged
    class NullRecorder:  # type: ignore[no-redef]
        """Same methods as the telemetry Recorder; records nothing."""

        samples = 0

        def sample(self, *args: Any, **kwargs: Any) -> None:
            pass

        def block(self, *args: Any, **kwargs: Any) -> None:
            pass

        def event(self, kind: str, message: str, **fields: Any) -> None:
            pass

        def close(self, timeout_s: float = 0.0) -> None:
            return None


def recorder(rec: Any) -> Any:
    """rec, or a NullRecorder when rec is None."""
    return NullRecorder() if rec is None else rec
