"""Open-loop, hardware-timed playing of input waveforms through a Bridge.

A session configures the bridge once, arms it, plays waveforms in chunks (so a
progress callback sees the run advance and the recorder gets blocks), and keeps
a continuous time axis across the waveforms it plays. The bridge's safe output
is set to the session's hold voltage: configure and disarm ramp the output to
it, so a session that ends where it holds leaves the hysteresis state alone.

A bridge handed over holding the stage at the session's rate — armed, or disarmed with
its safe output at ``held_v``, the input the stage holds (the service and ``run`` keep the
stage held between jobs, docs/service.md) — is not configured again: the session starts
from ``held_v``. With ``keep_armed`` the session leaves the bridge armed, holding its last
input; otherwise disarmed, which with the safe output at the hold does not move the stage.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_hil.errors import TrajectoryError
from piezo_hil.hal import Bridge, BridgeConfig
from piezo_hil.protocol.messages import SampleFlag

from ._recorder import recorder

Progress = Callable[[str, float], None]   # (phase, fraction done 0..1)


def text_progress(stream: Any = None, width: int = 30) -> Progress:
    """A progress bar on a terminal (stderr by default), for runs on a bench that take minutes."""
    import sys

    out = sys.stderr if stream is None else stream

    def show(phase: str, fraction: float) -> None:
        n = int(round(width * fraction))
        out.write(f"\r{phase[:32]:32s} [{'#' * n}{'.' * (width - n)}] {100 * fraction:5.1f} %")
        if fraction >= 1.0:
            out.write("\n")
        out.flush()

    return show


@dataclass
class Played:
    """What one waveform produced: time from the session's start (s), input (V), output (µm)."""

    t_s: np.ndarray
    u_v: np.ndarray
    y_um: np.ndarray
    true_um: np.ndarray | None
    saturated: int

    def __len__(self) -> int:
        return int(self.u_v.size)


def ramp(a_v: float, b_v: float, rate_v_per_s: float, rate_hz: int) -> np.ndarray:
    """Samples of a linear ramp from a (excluded) to b (included) at rate_v_per_s."""
    if not rate_v_per_s > 0:
        raise TrajectoryError(f"ramp rate must be > 0 V/s, got {rate_v_per_s!r}")
    n = max(1, int(round(abs(b_v - a_v) / rate_v_per_s * rate_hz)))
    return np.linspace(a_v, b_v, n + 1)[1:]


def through(levels_v: list[float], start_v: float, rate_v_per_s: float, rate_hz: int) -> np.ndarray:
    """A piecewise-linear waveform from start through each level at a constant rate (V/s)."""
    parts = []
    a = start_v
    for b in levels_v:
        if b != a:
            parts.append(ramp(a, b, rate_v_per_s, rate_hz))
        a = b
    return np.concatenate(parts) if parts else np.array([start_v])


class OpenLoopSession:
    """configure → arm → play … → disarm, with a continuous time axis and the recorder fed."""

    def __init__(self, bridge: Bridge, *, rate_hz: int = 1000, u_min_v: float = -2.0, u_max_v: float = 10.0,
                 hold_v: float | None = None, rec: Any = None, progress: Progress | None = None,
                 chunk_s: float = 10.0, keep_armed: bool = False, held_v: float | None = None,
                 bridge_opts: dict[str, Any] | None = None, safe_v: float | None = None) -> None:
        self.bridge = bridge
        self.rate_hz = int(rate_hz)
        self.u_min_v = float(u_min_v)
        self.u_max_v = float(u_max_v)
        self.hold_v = self.u_min_v if hold_v is None else float(hold_v)
        self.rec = recorder(rec)
        self.progress = progress
        self.chunk = max(1, int(chunk_s * self.rate_hz))
        self.t_next_s = 0.0
        # the output the bridge ramps to when disarmed or faulted; by default the hold, so that a
        # disarm at the end leaves the stage where it is
        self.safe_v = self.hold_v if safe_v is None else float(safe_v)
        self.last_u_v = self.safe_v        # a bridge just configured and armed outputs its safe value
        self.keep_armed = keep_armed
        self.bridge_opts = dict(bridge_opts or {})      # further BridgeConfig fields (slew, watchdog)
        self.held_v = held_v
        self.reused = False
        self._armed = False

    def _reuse(self) -> str | None:
        """How a bridge handed over holding the stage can be used without configuring it again:
        "armed" (held armed at this rate) or "configured" (disarmed at this rate, its safe output
        the input the stage holds: arming again does not move it)."""
        cfg = getattr(self.bridge, "config", None)
        phase = getattr(self.bridge, "phase", None)
        if cfg is None or int(cfg.sample_rate_hz) != self.rate_hz or not (
                cfg.u_min_v <= self.u_min_v + 1e-9 and cfg.u_max_v >= self.u_max_v - 1e-9):
            return None
        if phase == "armed":
            return "armed"
        if phase == "configured" and self.held_v is not None and abs(cfg.safe_v - self.held_v) < 1e-9:
            return "configured"
        return None

    def __enter__(self) -> OpenLoopSession:
        how = self._reuse()
        if how is not None:
            self.reused = True          # the stage is held: configuring again could move it
            if self.held_v is not None:
                self.last_u_v = float(self.held_v)
            if how == "configured":
                self.bridge.arm()
        else:
            if getattr(self.bridge, "phase", None) == "armed":
                self.bridge.disarm()
            self.bridge.configure(BridgeConfig(sample_rate_hz=self.rate_hz, u_min_v=self.u_min_v,
                                               u_max_v=self.u_max_v, safe_v=self.safe_v, **self.bridge_opts))
            self.bridge.arm()
        self._armed = True
        self.rec.event("config", "open-loop session", rate_hz=self.rate_hz, u_min_v=self.u_min_v,
                       u_max_v=self.u_max_v, hold_v=self.hold_v, safe_v=self.safe_v,
                       reused_held_bridge=how or "no")
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if self._armed:
            self._armed = False
            if not (self.keep_armed and exc_type is None):
                self.bridge.disarm()

    def check(self, u_v: np.ndarray, what: str) -> None:
        """Refuse a waveform beyond the allowed range before anything moves."""
        lo, hi = float(np.min(u_v)), float(np.max(u_v))
        if lo < self.u_min_v - 1e-9 or hi > self.u_max_v + 1e-9:
            raise TrajectoryError(f"{what}: input {lo:.4g}..{hi:.4g} V leaves the allowed range "
                                  f"{self.u_min_v:g}..{self.u_max_v:g} V")
        if not np.all(np.isfinite(u_v)):
            raise TrajectoryError(f"{what}: input contains NaN or inf")

    def play(self, u_v: np.ndarray, phase: str) -> Played:
        """Stream u_v (V) at the session rate; returns the samples. Records one block per chunk."""
        u = np.asarray(u_v, dtype=float).ravel()
        self.check(u, phase)
        self.rec.event("phase", phase, samples=int(u.size), t_s=self.t_next_s)
        ys, ts, sat = [], [], 0
        truth: list[np.ndarray] | None = []
        n = u.size
        for a in range(0, n, self.chunk):
            seg = u[a:a + self.chunk]
            res = self.bridge.stream(seg)
            t = self.t_next_s + np.arange(seg.size) / self.rate_hz
            self.t_next_s += seg.size / self.rate_hz
            self.rec.block(t, seg, res.y_um, res.true_um)
            ys.append(res.y_um)
            ts.append(t)
            sat += res.count(SampleFlag.SATURATED)
            if truth is not None:
                if res.true_um is None:
                    truth = None
                else:
                    truth.append(res.true_um)
            if self.progress is not None:
                self.progress(phase, min(1.0, (a + seg.size) / n))
        self.last_u_v = float(u[-1])
        return Played(np.concatenate(ts), u, np.concatenate(ys),
                      None if truth is None else np.concatenate(truth), sat)

    def hold(self, seconds: float, phase: str = "hold") -> Played:
        return self.play(np.full(max(1, int(math.ceil(seconds * self.rate_hz))), self.last_u_v), phase)
