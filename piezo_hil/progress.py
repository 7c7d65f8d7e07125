"""Progress of long work: the phase, how far it is, and the remaining time.

A job reports progress through the small :class:`Progress` interface::

    progress.phase("major loop", total=180.0)   # total in the job's own unit (s of stage time, samples…)
    progress.update(42.0)                        # done so far, same unit
    progress.finish()

The remaining time is estimated from the wall clock: the time spent on the phase so far
scaled by what is left. :class:`TerminalProgress` draws a bar on a terminal and writes
plain lines (start, every 10 %, end) when stderr is not a terminal; :class:`ProgressState`
keeps the latest snapshot for the service and hands changes to a callback.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import asdict, dataclass
from typing import Callable, Protocol, TextIO


class Progress(Protocol):
    def phase(self, name: str, total: float | None = None) -> None: ...
    def update(self, done: float, message: str = "") -> None: ...
    def finish(self) -> None: ...


@dataclass
class Snapshot:
    """Where a job is: phase name, done/total (None: unknown), elapsed and remaining wall time (s)."""

    phase: str = ""
    done: float = 0.0
    total: float | None = None
    fraction: float | None = None
    elapsed_s: float = 0.0
    eta_s: float | None = None
    message: str = ""

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


class _Tracker:
    """Shared bookkeeping: phase start time, fraction and ETA."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._t0 = clock()
        self.snap = Snapshot()

    def start(self, name: str, total: float | None) -> None:
        if total is not None and not total > 0:
            total = None
        self._t0 = self._clock()
        self.snap = Snapshot(phase=name, total=total, fraction=0.0 if total else None)

    def set(self, done: float, message: str) -> None:
        s = self.snap
        s.done = float(done)
        s.message = message
        s.elapsed_s = self._clock() - self._t0
        if s.total:
            s.fraction = min(1.0, max(0.0, s.done / s.total))
            s.eta_s = s.elapsed_s * (1.0 - s.fraction) / s.fraction if s.fraction > 0 else None


def format_duration(seconds: float | None) -> str:
    """'1:02:03', '2:05' or '--:--' when unknown."""
    if seconds is None:
        return "--:--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


class NullProgress:
    """Progress that goes nowhere."""

    def phase(self, name: str, total: float | None = None) -> None:
        pass

    def update(self, done: float, message: str = "") -> None:
        pass

    def finish(self) -> None:
        pass


class TerminalProgress:
    """A bar on a terminal (redrawn at most every `min_interval_s`), plain lines otherwise."""

    WIDTH = 28

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None,
                 min_interval_s: float = 0.1, clock: Callable[[], float] = time.monotonic) -> None:
        self._out = stream if stream is not None else sys.stderr
        self._tty = tty if tty is not None else bool(getattr(self._out, "isatty", lambda: False)())
        self._min = min_interval_s
        self._clock = clock
        self._tr = _Tracker(clock)
        self._last_draw = -1e18
        self._last_decile = -1
        self._active = False
        self._lock = threading.Lock()

    def phase(self, name: str, total: float | None = None) -> None:
        with self._lock:
            self._end_line()
            self._tr.start(name, total)
            self._active = True
            self._last_decile = 0
            if self._tty:
                self._draw()
            else:
                self._line(f"{name}: started" + (f" ({total:g} to do)" if self._tr.snap.total else ""))

    def update(self, done: float, message: str = "") -> None:
        with self._lock:
            if not self._active:
                self._tr.start("working", None)
                self._active = True
            self._tr.set(done, message)
            s = self._tr.snap
            if self._tty:
                if self._clock() - self._last_draw >= self._min:
                    self._draw()
            elif s.fraction is not None:
                decile = int(s.fraction * 10)
                if decile > self._last_decile and decile < 10:
                    self._last_decile = decile
                    self._line(f"{s.phase}: {decile * 10}%, about {format_duration(s.eta_s)} left"
                               + (f" — {message}" if message else ""))

    def finish(self) -> None:
        with self._lock:
            if not self._active:
                return
            s = self._tr.snap
            s.elapsed_s = self._clock() - self._tr._t0
            if self._tty:
                if s.total:
                    s.fraction, s.eta_s = 1.0, 0.0
                self._draw()
                self._out.write("\n")
                self._out.flush()
            else:
                self._line(f"{s.phase}: done in {format_duration(s.elapsed_s)}")
            self._active = False

    # -- drawing --
    def _draw(self) -> None:
        s = self._tr.snap
        if s.fraction is not None:
            n = int(round(s.fraction * self.WIDTH))
            bar = "[" + "#" * n + "." * (self.WIDTH - n) + f"] {s.fraction * 100:5.1f}%"
            tail = f"  {format_duration(s.eta_s)} left"
        else:
            bar = f"{format_duration(s.elapsed_s)} elapsed"
            tail = ""
        msg = f"  {s.message}" if s.message else ""
        self._out.write(f"\r\x1b[K{s.phase:<14} {bar}{tail}{msg}")
        self._out.flush()
        self._last_draw = self._clock()

    def _end_line(self) -> None:
        if self._active and self._tty:
            self._out.write("\n")

    def _line(self, text: str) -> None:
        self._out.write(f"piezo-hil: {text}\n")
        self._out.flush()


class ProgressState:
    """Keeps the latest snapshot (thread-safe) and calls `on_change(snapshot_dict)` on phase
    changes and at most every `min_interval_s` on updates — the service turns those into events."""

    def __init__(self, on_change: Callable[[dict[str, object]], None] | None = None, *,
                 min_interval_s: float = 0.5, clock: Callable[[], float] = time.monotonic) -> None:
        self._tr = _Tracker(clock)
        self._on = on_change
        self._min = min_interval_s
        self._clock = clock
        self._last = -1e18
        self._lock = threading.Lock()

    def phase(self, name: str, total: float | None = None) -> None:
        with self._lock:
            self._tr.start(name, total)
            snap = self._tr.snap.as_dict()
            self._last = self._clock()
        if self._on:
            self._on(snap)

    def update(self, done: float, message: str = "") -> None:
        with self._lock:
            self._tr.set(done, message)
            due = self._clock() - self._last >= self._min
            snap = self._tr.snap.as_dict()
            if due:
                self._last = self._clock()
        if due and self._on:
            self._on(snap)

    def finish(self) -> None:
        with self._lock:
            s = self._tr.snap
            if s.total:
                s.fraction, s.eta_s, s.done = 1.0, 0.0, s.total
            snap = s.as_dict()
        if self._on:
            self._on(snap)

    def snapshot(self) -> dict[str, object]:
        with self._lock:
            return self._tr.snap.as_dict()
