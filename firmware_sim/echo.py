"""A trivial byte device: it sends back what it receives.

It is the load for transport tests and for the raw round-trip baseline of
``scripts/bench_bridge.py`` (the same link with no protocol on it). With
``tick_s`` set it also emits one ``b"."`` per tick from ``poll``, so that tests
can see the servers honour ``poll_interval_s`` the way a real-time firmware needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class EchoDevice:
    """ByteDevice that echoes input; optionally ticks (see module docstring)."""

    tick_s: float | None = None
    received: int = 0
    ticks: int = 0
    links_lost: int = 0
    _next_tick_s: float | None = field(default=None, repr=False)
    _last_now_s: float = field(default=0.0, repr=False)

    def receive(self, data: bytes, now_s: float) -> bytes:
        self.received += len(data)
        return bytes(data) + self.poll(now_s)

    def poll(self, now_s: float) -> bytes:
        self._last_now_s = now_s
        if self.tick_s is None:
            return b""
        if self._next_tick_s is None:
            self._next_tick_s = now_s + self.tick_s
            return b""
        n = 0
        while now_s >= self._next_tick_s:
            self._next_tick_s += self.tick_s
            n += 1
        self.ticks += n
        return b"." * n

    def poll_interval_s(self) -> float:
        if self.tick_s is None:
            return math.inf
        if self._next_tick_s is None:
            return 0.0
        return max(0.0, self._next_tick_s - self._last_now_s)

    def link_lost(self, now_s: float) -> None:
        self.links_lost += 1
        self._next_tick_s = None
