"""An in-process Transport onto a ByteDevice: framing exercised without a process boundary.

``write`` hands the frame to the device at once (lockstep devices answer synchronously);
``read`` returns what the device has said, polling a real-time device's clock until
something arrives or the timeout passes. ``cut()`` simulates a pulled cable.
"""

from __future__ import annotations

import time
from typing import Callable, Protocol

from piezo_hil.errors import BridgeConnectionError


class ByteDevice(Protocol):
    def receive(self, data: bytes, now_s: float) -> bytes: ...
    def poll(self, now_s: float) -> bytes: ...
    def poll_interval_s(self) -> float: ...
    def link_lost(self, now_s: float) -> None: ...


class LoopTransport:
    """Transport whose far end is a ByteDevice in this process."""

    def __init__(self, device: ByteDevice, clock: Callable[[], float] = time.monotonic) -> None:
        self.device = device
        self.clock = clock
        self._rx = bytearray()
        self._cut = False
        self._closed = False
        self.bytes_written = 0
        self._real_clock = clock is time.monotonic

    def write(self, data: bytes) -> None:
        if self._closed:
            raise BridgeConnectionError("loop transport is closed")
        self.bytes_written += len(data)
        if self._cut:
            return
        out = self.device.receive(bytes(data), self.clock())
        if out:
            self._rx += out

    def read(self, timeout_s: float) -> bytes:
        if self._closed:
            raise BridgeConnectionError("loop transport is closed")
        if not self._rx and not self._cut:
            deadline = time.monotonic() + timeout_s
            while True:
                out = self.device.poll(self.clock())
                if out:
                    self._rx += out
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                if self._real_clock:
                    time.sleep(min(left, max(self.device.poll_interval_s(), 0.0), 0.002))
        elif self._cut:
            time.sleep(timeout_s)
        data = bytes(self._rx)
        self._rx.clear()
        return data

    def cut(self) -> None:
        """Simulate a pulled cable: frames vanish both ways, the device hears nothing."""
        self._cut = True
        self._rx.clear()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if not self._cut:
                self.device.link_lost(self.clock())
