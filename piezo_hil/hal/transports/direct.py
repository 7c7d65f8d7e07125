"""An in-process transport: the host calls the byte device directly (no process, no port).

It keeps the Transport contract so that the same host code runs over it: ``write`` hands
the frame to ``device.receive``, ``read`` returns what the device answered or, when nothing
is waiting, polls the device until its next tick or the timeout (sleeping, not spinning).
A lockstep device (``poll_interval_s() == inf``) with nothing to say returns ``b""`` at once:
nothing can arrive later, since no time passes for it between host calls.
"""

from __future__ import annotations

import math
import time

from piezo_hil.hal.transports.base import TransportBase

__all__ = ["DirectTransport"]


class DirectTransport(TransportBase):
    """Transport over a ByteDevice living in this process (``firmware_sim`` or an echo device)."""

    kind = "direct"

    def __init__(self, device: object, url: str = "direct://") -> None:
        super().__init__(url)
        self.device = device
        self._pending = bytearray()
        self._next_poll_s = time.monotonic() + self._interval()

    def _interval(self) -> float:
        dt = float(self.device.poll_interval_s())  # type: ignore[attr-defined]
        return dt if dt >= 0.0 else 0.0

    def _service(self, now_s: float) -> None:
        if now_s >= self._next_poll_s:
            self._pending += self.device.poll(now_s)  # type: ignore[attr-defined]
            self._next_poll_s = now_s + self._interval()

    def _write(self, data: bytes) -> None:
        now = time.monotonic()
        self._service(now)
        self._pending += self.device.receive(data, now)  # type: ignore[attr-defined]
        self._next_poll_s = now + self._interval()

    def _read(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            self._service(now)
            if self._pending:
                out = bytes(self._pending)
                self._pending.clear()
                return out
            if math.isinf(self._next_poll_s) or now >= deadline:
                return b""
            time.sleep(max(0.0, min(deadline, self._next_poll_s) - time.monotonic()))

    def _close(self) -> None:
        self.device.link_lost(time.monotonic())  # type: ignore[attr-defined]
