"""A trivial byte device: it sends back what it receives.

It is the load for transport tests and for the raw round-trip baseline of
``scripts/bench_bridge.py`` (the same link with no protocol on it). With
``tick_s`` set it also emits one ``b"."`` per tick from ``poll``, so that tests
can see the servers honour ``poll_interval_s`` the way a real-time firmware needs.
"""

from __future__ import annotations

import math
import struct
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


_SAMPLE = struct.Struct("<IIQ")  # seq, misses so far, spare: 16 bytes like a small servo sample


@dataclass
class PacedEchoDevice:
    """A raw servo loop with no protocol: the real-time ceiling of a link.

    Every ``1/rate_hz`` s (from the first host byte on) it sends a 16-byte sample
    ``<seq u32, misses u32, 0 u64>``; the host must send back 16 bytes starting with that
    ``seq`` before the next tick, or a deadline miss is counted (once per late or skipped tick,
    as the servo firmware counts them). A benchmark reads ``misses`` from the last sample.
    """

    rate_hz: float
    seq: int = 0
    misses: int = 0
    ticks: int = 0
    answered: int = -1
    _next_tick_s: float | None = field(default=None, repr=False)
    _last_now_s: float = field(default=0.0, repr=False)
    _rx: bytearray = field(default_factory=bytearray, repr=False)

    def receive(self, data: bytes, now_s: float) -> bytes:
        self._rx += data
        while len(self._rx) >= 16:
            seq = _SAMPLE.unpack_from(self._rx)[0]
            del self._rx[:16]
            if seq == self.seq:
                self.answered = seq
        if self._next_tick_s is None:
            self._next_tick_s = now_s  # the first host byte starts the clock
        return self.poll(now_s)

    def poll(self, now_s: float) -> bytes:
        self._last_now_s = now_s
        if self._next_tick_s is None or now_s < self._next_tick_s:
            return b""
        period = 1.0 / self.rate_hz
        late_ticks = int((now_s - self._next_tick_s) / period)  # ticks this process itself slept through
        if self.ticks > 0 and self.answered != self.seq:
            self.misses += 1
        self.misses += late_ticks
        self.ticks += 1 + late_ticks
        self.seq += 1 + late_ticks
        self._next_tick_s += (1 + late_ticks) * period
        return _SAMPLE.pack(self.seq & 0xFFFFFFFF, self.misses & 0xFFFFFFFF, 0)

    def poll_interval_s(self) -> float:
        if self._next_tick_s is None:
            return math.inf
        return max(0.0, self._next_tick_s - self._last_now_s)

    def link_lost(self, now_s: float) -> None:
        self._next_tick_s = None
        self._rx.clear()
        self.seq = self.misses = self.ticks = 0
        self.answered = -1
