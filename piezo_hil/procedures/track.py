"""Closed-loop tracking through the Bridge (thesis §3.4, §3.5, §4.5), from a full-loop initialised state.

    res = track(bridge, ctrl, trajectory, rate_hz=50_000, periods=20)

1. (optional, default on) full-loop initialisation (§2.2.3, §3.2.1) played open loop at the
   tracking rate: 0 → +10 V → -2 V at 0.1 V/s, hold 10 s, then to the starting input (0 V: "a loop
   starting from zero input", §3.4.1) at the same rate and a short hold;
2. the trajectory is anchored at the measured starting position, evaluated on the control
   grid and validated (range, speed) before anything moves;
3. servo mode at ``rate_hz``: per tick the trajectory filter (eq. 3.24, started at the
   stage's position and at rest) gives the desired state, the controller the input;
4. metrics (§3.4.3) on the measured and, on the twin, the true position.

A fault during tracking leaves the bridge disarmed at its safe output; everything recorded
up to the fault is kept: the raised FaultError carries it as ``exc.partial`` (a TrackResult).
``rec`` is a telemetry recorder (see docs/architecture.md); None records nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from piezo_hil.control.trajectory_filter import TrajectoryFilter
from piezo_hil.errors import BridgeError, FaultError
from piezo_hil.hal import Bridge, BridgeConfig
from piezo_hil.metrics import TrackingMetrics, tracking_metrics_pair
from piezo_hil.trajectories import Trajectory, TrajectoryLimits, check_trajectory


class Controller(Protocol):
    term_names: tuple[str, ...]
    theta_names: tuple[str, ...]

    def reset(self, y0_um: float, u0_v: float) -> None: ...
    def step(self, y_um: float, ref: Sequence[float], dt_s: float) -> float: ...


class _NullRecorder:
    def sample(self, *a: Any, **k: Any) -> None: ...
    def block(self, *a: Any, **k: Any) -> None: ...
    def event(self, *a: Any, **k: Any) -> None: ...


class _Shifted(Trajectory):
    """A trajectory offset so that it starts at the stage's position."""

    def __init__(self, base: Trajectory, shift_um: float) -> None:
        self.base = base
        self.shift = shift_um
        self.name = base.name
        self.period_s = base.period_s

    def evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        y, yd, ydd = self.base.evaluate(t_s)
        return y + self.shift, yd, ydd


INIT_CHUNK = 1 << 16     # samples per stream() call during initialisation


@dataclass(frozen=True)
class InitConfig:
    """Full-loop initialisation (§3.2.1), played open loop at ``rate_hz``."""

    top_v: float = 10.0
    bottom_v: float = -2.0
    rate_v_per_s: float = 0.1
    hold_s: float = 10.0
    start_v: float = 0.0
    start_hold_s: float = 1.0
    rate_hz: int | None = None       # None: the rate of what follows (see full_loop_initialise)


@dataclass
class TrackResult:
    t_s: np.ndarray
    u_v: np.ndarray
    y_um: np.ndarray
    y_true_um: np.ndarray | None
    yd_um: np.ndarray
    yr_um: np.ndarray
    theta: np.ndarray                          # (n, n_theta) every tick
    metrics: dict[str, TrackingMetrics] = field(default_factory=dict)
    y0_um: float = 0.0
    u0_v: float = 0.0
    complete: bool = True
    faults: list[str] = field(default_factory=list)


def initialisation_waveform(c: InitConfig, rate_hz: int) -> np.ndarray:
    """0 → top → bottom at rate_v_per_s, hold, → start_v, hold; sampled at rate_hz."""
    fs = rate_hz
    def ramp(a: float, b: float) -> np.ndarray:
        n = max(1, int(round(abs(b - a) / c.rate_v_per_s * fs)))
        return np.linspace(a, b, n + 1)[1:]
    parts = [ramp(0.0, c.top_v), ramp(c.top_v, c.bottom_v), np.full(int(c.hold_s * fs), c.bottom_v)]
    if c.start_v != c.bottom_v:
        parts.append(ramp(c.bottom_v, c.start_v))
    parts.append(np.full(max(1, int(c.start_hold_s * fs)), c.start_v))
    return np.concatenate(parts)


def full_loop_initialise(bridge: Bridge, c: InitConfig = InitConfig(), rec: Any = None,
                         u_min_v: float = -2.0, u_max_v: float = 10.0, rate_hz: int | None = None) -> float:
    """Play the initialisation open loop; returns the measured position at the end (µm).
    The bridge is left configured and disarmed, holding ``c.start_v`` as its safe output.

    Run it at the sample rate of the experiment that follows (``c.rate_hz`` or ``rate_hz``):
    the emulated bridge starts a fresh twin when the sample rate is reconfigured, which
    would lose the initialised state."""
    rec = rec or _NullRecorder()
    fs = c.rate_hz or rate_hz
    if fs is None:
        raise ValueError("full_loop_initialise: give the sample rate (InitConfig.rate_hz or rate_hz)")
    bridge.configure(BridgeConfig(sample_rate_hz=fs, u_min_v=u_min_v, u_max_v=u_max_v,
                                  safe_v=c.start_v))
    u = initialisation_waveform(c, fs)
    rec.event("phase", "full-loop initialisation", samples=int(u.size), rate_hz=fs)
    bridge.arm()
    last_y = np.empty(0)
    try:
        # in chunks: bounded memory, and the host never goes quiet long enough for the watchdog
        for k in range(0, u.size, INIT_CHUNK):
            chunk = u[k:k + INIT_CHUNK]
            res = bridge.stream(chunk)
            rec.block((k + np.arange(chunk.size)) / fs, chunk, res.y_um, res.true_um)
            last_y = res.y_um
    finally:
        bridge.disarm()
    return float(np.mean(last_y[-max(1, min(last_y.size, fs // 10)):]))


def track(bridge: Bridge, ctrl: Controller, trajectory: Trajectory, rate_hz: int = 50_000,
          periods: float = 20.0, duration_s: float | None = None, initialise: InitConfig | None = InitConfig(),
          limits: TrajectoryLimits | None = None, v_max_um_s: float = 20_000.0,
          u_min_v: float = -2.0, u_max_v: float = 10.0, use_filter: bool = True,
          anchor: bool = True, anchor_offset_um: float = 0.0, rec: Any = None) -> TrackResult:
    """Track ``trajectory`` in servo mode. With ``anchor`` it is taken relative to the measured
    start position plus ``anchor_offset_um`` (the trajectory filter bridges the offset); a
    margin above a start at the bottom of the range keeps the return leg within the input range."""
    rec = rec or _NullRecorder()
    if duration_s is None:
        if trajectory.period_s is None:
            raise ValueError("track: give duration_s for a trajectory without a period")
        duration_s = periods * trajectory.period_s
    start_v = initialise.start_v if initialise is not None else 0.0
    if initialise is not None:
        full_loop_initialise(bridge, initialise, rec, u_min_v, u_max_v, rate_hz=rate_hz)
    info = bridge.info
    if limits is None:
        lo, hi = info.y_range_um
        limits = TrajectoryLimits(lo, hi - 4 * info.y_lsb_um, v_max_um_s)   # below ADC saturation
    bridge.configure(BridgeConfig(sample_rate_hz=rate_hz, u_min_v=u_min_v, u_max_v=u_max_v, safe_v=start_v))
    bridge.arm()
    try:
        first = bridge.servo_begin()
    except BridgeError:
        bridge.disarm()
        raise
    y0 = first.y_um
    traj = _Shifted(trajectory, y0 + anchor_offset_um) if anchor else trajectory
    try:
        ref = check_trajectory(traj, duration_s, rate_hz, limits)
    except Exception:
        bridge.servo_end()
        bridge.disarm()
        raise
    n = ref.t_s.size
    dt = 1.0 / rate_hz
    yr = ref.y_um.tolist()
    yrd = ref.yd_um_s.tolist()
    yrdd = ref.ydd_um_s2.tolist()
    u0 = first.u_applied_v
    ctrl.reset(y0, u0)
    filt = TrajectoryFilter()
    filt.reset(y0, 0.0, yr[0], yrd[0])
    has_truth = first.true_um is not None
    us: list[float] = []
    ys: list[float] = []
    yts: list[float] = []
    yds: list[float] = []
    thetas: list[tuple[float, ...]] = []
    rec.event("phase", "tracking", trajectory=ref.name, rate_hz=rate_hz, samples=n, y0_um=y0, u0_v=u0)
    s = first
    faults: list[str] = []
    step = ctrl.step
    servo_step = bridge.servo_step
    fstep = filt.step
    get_theta = getattr(ctrl, "theta", None)
    term_values = getattr(ctrl, "term_values", None)
    sample = rec.sample
    try:
        for k in range(n):
            y = s.y_um
            if use_filter:
                r = fstep(yr[k], yrd[k], yrdd[k], dt)
            else:
                r = (yr[k], yrd[k], yrdd[k])
            u = step(y, r, dt)
            ys.append(y)
            yds.append(r[0])
            us.append(u)
            th = ctrl.theta if get_theta is not None else ()
            thetas.append(th)
            if has_truth:
                yts.append(s.true_um)  # type: ignore[arg-type]
            sample(k * dt, u, y, s.true_um, r[0], r[1], term_values() if term_values else (), th, s.flags)
            s = servo_step(u)
    except FaultError as exc:
        faults.append(f"{exc.name or 'fault'}: {exc}")
        rec.event("fault", str(exc), code=exc.code, name=exc.name, tick=len(us))
        exc.partial = _result(ref.t_s[:len(us)], us, ys, yts if has_truth else None, yds,  # type: ignore[attr-defined]
                              yr[:len(us)], thetas, ref.period_s, y0, u0, False, faults)
        try:
            bridge.disarm()
        except BridgeError:
            pass
        raise
    bridge.servo_end()
    bridge.disarm()
    res = _result(ref.t_s, us, ys, yts if has_truth else None, yds, yr, thetas, ref.period_s, y0, u0, True, faults)
    rec.event("phase", "tracking done", **{f"{k}_{m}": v for k, mm in res.metrics.items()
                                              for m, v in mm.as_dict().items()})
    return res


def _result(t: np.ndarray, us: list[float], ys: list[float], yts: list[float] | None, yds: list[float],
            yr: list[float], thetas: list[tuple[float, ...]], period: float | None, y0: float, u0: float,
            complete: bool, faults: list[str]) -> TrackResult:
    ya = np.asarray(ys)
    yda = np.asarray(yds)
    yta = np.asarray(yts) if yts is not None else None
    m: dict[str, TrackingMetrics] = {}
    if len(ys) >= 2 and (period is None or t[-1] - t[0] >= 2 * period):
        m = tracking_metrics_pair(t, ya, yta, yda, period)
    return TrackResult(t, np.asarray(us), ya, yta, yda, np.asarray(yr), np.asarray(thetas, dtype=float),
                       m, y0, u0, complete, faults)
