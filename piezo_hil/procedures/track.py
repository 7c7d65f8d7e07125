"""Closed-loop tracking through the Bridge (thesis §3.4, §3.5, §4.5), from a full-loop initialised state.

    res = track(bridge, ctrl, trajectory, rate_hz=50_000, periods=20)

1. (optional, default on) the full-loop initialisation of ``procedures.initialise`` (§2.2.3,
   §3.2.1) played open loop at the tracking rate: → +10 V → -2 V at 0.1 V/s, hold 10 s, then to
   the starting input (0 V: "a loop starting from zero input", §3.4.1) at the same rate and a
   short hold (:class:`StartConfig`);
2. before anything moves, the trajectory's speed, acceleration and span are checked; after the
   initialisation it is anchored at the measured starting position and its absolute range
   checked before servo mode begins;
3. servo mode at ``rate_hz``: per tick the trajectory filter (eq. 3.24, started at the
   stage's position and at rest) gives the desired state, the controller the input;
4. metrics (§3.4.3) on the measured and, on the twin, the true position.

A fault during tracking leaves the bridge disarmed at its safe output; everything recorded
up to the fault is kept: the raised FaultError carries it as ``exc.partial`` (a TrackResult).
``rec`` is a telemetry recorder (see docs/architecture.md); None records nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from piezo_hil.control.trajectory_filter import TrajectoryFilter
from piezo_hil.errors import BridgeError, FaultError, TrajectoryError
from piezo_hil.hal import Bridge, BridgeConfig
from piezo_hil.metrics import TrackingMetrics, tracking_metrics_pair
from piezo_hil.telemetry import NullRecorder
from piezo_hil.trajectories import Trajectory, TrajectoryLimits, check_trajectory

from ._session import OpenLoopSession, Progress, through
from .initialise import InitConfig, run_initialisation

# called every HOOK_TICKS ticks with (tick, ticks in all); may raise to stop (e.g. JobStopped)
TickHook = Callable[[int, int], None]


class Controller(Protocol):
    term_names: tuple[str, ...]
    theta_names: tuple[str, ...]

    def reset(self, y0_um: float, u0_v: float) -> None: ...
    def step(self, y_um: float, ref: Sequence[float], dt_s: float) -> float: ...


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


INIT_CHUNK = 1 << 13      # samples per stream() call of the open-loop lead-in: short, so that recording
                         # a chunk never keeps the host silent for a watchdog period
HOOK_TICKS = 1000        # the tracking loop calls its hook every this many ticks


@dataclass(frozen=True)
class StartConfig:
    """Where tracking starts after the initialisation: the input is taken from the hold
    (init's bottom) to ``start_v`` at ``rate_v_per_s`` and held ``hold_s`` ("a loop starting
    from zero input", §3.4.1)."""

    start_v: float = 0.0
    hold_s: float = 1.0
    rate_v_per_s: float = 0.1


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


def full_loop_initialise(bridge: Bridge, init: InitConfig | None = InitConfig(), start: StartConfig = StartConfig(),
                         *, rate_hz: int, rec: Any = None, u_min_v: float = -2.0, u_max_v: float = 10.0,
                         progress: Progress | None = None, held_v: float | None = None,
                         keep_armed: bool = False, bridge_opts: dict[str, Any] | None = None,
                         safe_v: float | None = None) -> float:
    """The full-loop initialisation of ``piezo_hil.procedures.initialise`` (skipped with
    ``init=None``: the stage is already initialised and held), then the way to the start input
    and its hold, all open loop at ``rate_hz``. Returns the measured position at the end (µm).

    A later reconfiguration to another sample rate keeps the stage's state. The
    bridge is left holding ``start.start_v`` (armed with ``keep_armed``, else disarmed with
    that as its safe output)."""
    rate_hz = int(rate_hz)
    if init is not None and init.sample_rate_hz != rate_hz:
        init = replace(init, sample_rate_hz=rate_hz)
    ramp_rate = start.rate_v_per_s if init is None else init.rate_v_per_s
    with OpenLoopSession(bridge, rate_hz=rate_hz, u_min_v=u_min_v, u_max_v=u_max_v, hold_v=start.start_v,
                         rec=rec, progress=progress, chunk_s=INIT_CHUNK / rate_hz, keep_armed=keep_armed,
                         held_v=held_v, bridge_opts=bridge_opts, safe_v=safe_v) as s:
        if init is not None:
            run_initialisation(s, init)
        if s.last_u_v != start.start_v:
            s.play(through([start.start_v], s.last_u_v, ramp_rate, rate_hz), "to the start input")
        last = s.hold(start.hold_s, "start")
    return float(np.mean(last.y_um[-max(1, min(last.y_um.size, rate_hz // 10)):]))


def track(bridge: Bridge, ctrl: Controller, trajectory: Trajectory, rate_hz: int = 50_000,
          periods: float = 20.0, duration_s: float | None = None, initialise: InitConfig | None = InitConfig(),
          limits: TrajectoryLimits | None = None, v_max_um_s: float = 20_000.0,
          u_min_v: float = -2.0, u_max_v: float = 10.0, use_filter: bool = True,
          anchor: bool = True, anchor_offset_um: float = 0.0, rec: Any = None,
          start: StartConfig | None = None, held_v: float | None = None,
          progress: Progress | None = None, hook: TickHook | None = None,
          bridge_opts: dict[str, Any] | None = None, safe_v: float | None = None) -> TrackResult:
    """Track ``trajectory`` in servo mode. With ``anchor`` it is taken relative to the measured
    start position plus ``anchor_offset_um`` (the trajectory filter bridges the offset); a
    margin above a start at the bottom of the range keeps the return leg within the input range.

    ``start`` (default ``StartConfig()`` after an initialisation, nothing without) is the lead-in
    to the start input. ``initialise=None`` skips the initialisation (the stage is already
    initialised, held at ``held_v``); without a lead-in either, a bridge held armed at
    ``rate_hz`` goes straight into servo mode. ``progress(phase, fraction)`` sees the lead-in; ``hook`` is
    called every HOOK_TICKS ticks of tracking and may raise to stop it. ``safe_v`` is the output
    the bridge ramps to when disarmed or faulted (default: the start input, so that the end of a
    run leaves the stage where it started)."""
    rec = rec or NullRecorder()
    if duration_s is None:
        if trajectory.period_s is None:
            raise ValueError("track: give duration_s for a trajectory without a period")
        duration_s = periods * trajectory.period_s
    if start is None and initialise is not None:
        start = StartConfig()
    start_v = start.start_v if start is not None else (held_v if held_v is not None else 0.0)
    info = bridge.info
    if limits is None:
        lo, hi = info.y_range_um
        limits = TrajectoryLimits(lo, hi - 4 * info.y_lsb_um, v_max_um_s)   # below ADC saturation
    # refuse what can be refused before anything moves: speed, acceleration, and (anchored) span
    pre = check_trajectory(trajectory, duration_s, rate_hz,
                           TrajectoryLimits(-math.inf, math.inf, limits.v_max_um_s, limits.a_max_um_s2)
                           if anchor else limits)
    span = float(np.ptp(pre.y_um)) + abs(anchor_offset_um)
    if anchor and span > limits.y_max_um - limits.y_min_um:
        raise TrajectoryError(f"{trajectory.name}: refused - it spans {span:.6g} um, more than the stage's "
                              f"range [{limits.y_min_um:g}, {limits.y_max_um:g}] um")
    if start is not None:
        full_loop_initialise(bridge, initialise, start, rate_hz=rate_hz,
                             rec=rec, u_min_v=u_min_v, u_max_v=u_max_v, progress=progress, held_v=held_v,
                             keep_armed=True, bridge_opts=bridge_opts, safe_v=safe_v)
    cur = getattr(bridge, "config", None)
    if not (bridge.phase == "armed" and cur is not None and int(cur.sample_rate_hz) == int(rate_hz)):
        if bridge.phase == "armed":
            bridge.disarm()
        bridge.configure(BridgeConfig(sample_rate_hz=rate_hz, u_min_v=u_min_v, u_max_v=u_max_v,
                                      safe_v=start_v if safe_v is None else safe_v, **(bridge_opts or {})))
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
            if hook is not None and k % HOOK_TICKS == 0:
                hook(k, n)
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
    if len(ys) >= 2 and (period is None or t[-1] - t[0] + 1.5 * (t[1] - t[0]) >= 2 * period):
        m = tracking_metrics_pair(t, ya, yta, yda, period)
    return TrackResult(t, np.asarray(us), ya, yta, yda, np.asarray(yr), np.asarray(thetas, dtype=float),
                       m, y0, u0, complete, faults)
