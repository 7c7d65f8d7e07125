"""The procedures as jobs: ``job(ctx) -> dict`` for the CLI and the service (piezo_hil.jobs).

Each job reads the validated configuration from its context, drives the bridge through the
procedures of this package, reports progress, honours a stop at every chunk or every
``HOOK_TICKS`` ticks, and keeps the stage state between jobs:

* the open-loop steps (init, identify) run at ``rates.stream_hz`` — by default the servo
  rate, so that the held, initialised stage is handed to tracking without reconfiguring (a
  rate change itself keeps the stage's state, on a bench and on the twin);
* while a job drives the stage, the bridge's safe output is the input the stage is held at
  (``init.bottom_v`` after the initialisation, ``trajectory.start_v`` for tracking), so that a
  disarm — at the end of a step, on a stop or a fault — does not disturb the hysteresis state;
  ``stage.safe_v`` is what the bridge holds before the first job;
* a job that ends well leaves the bridge disarmed at that hold, its state known; the next job
  (inside ``run`` or in the service) finds it at its rate and arms it again without configuring
  it (a bridge handed over armed is used as it is);
* ``ctx.state`` says whether the stage is initialised and holds the identified model; the model
  is also saved to ``identify.model_file`` and later runs load it from there.

Every sample the bridge streams is recorded: the open-loop steps hand each chunk to the
recorder as one block (``rec.block``), tracking records every tick. Only the Rerun viewer may
be sent fewer points; the MCAP file holds the whole stream.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from piezo_hil.config import Config, servo_rate_hz
from piezo_hil.errors import DataError
from piezo_hil.jobs import JobContext, keepalive
from piezo_hil.models.dahl import DahlParams, load_model, save_model

from ._session import OpenLoopSession, through
from .initialise import InitConfig, run_initialisation

CHUNK_SAMPLES = 1 << 13           # per stream() call: stop and progress are checked in between


# --- small pieces -----------------------------------------------------------------------------
def open_loop_rate_hz(cfg: Config) -> int:
    """The open-loop rate: rates.stream_hz, or the servo rate when it is 0."""
    return int(round(cfg.rates.stream_hz if cfg.rates.stream_hz > 0 else servo_rate_hz(cfg)))


PSEUDO_STATIC_RATE_HZ = 1000     # validate, feedforward: they initialise themselves, slow inputs


def pseudo_static_rate_hz(cfg: Config) -> int:
    """The rate of validate and feedforward: rates.stream_hz, or 1 kHz when it is 0 (they start
    with their own initialisation, so no state has to carry over, and their inputs are slow)."""
    return int(round(cfg.rates.stream_hz)) if cfg.rates.stream_hz > 0 else PSEUDO_STATIC_RATE_HZ


def init_config(cfg: Config, rate_hz: int) -> InitConfig:
    i = cfg.init
    return InitConfig(bottom_v=i.bottom_v, top_v=i.top_v, rate_v_per_s=i.rate_v_per_s, hold_s=i.hold_s,
                      sample_rate_hz=int(rate_hz))


class StepProgress:
    """The procedures' ``progress(phase, fraction)`` onto the job's progress, checking for a stop."""

    def __init__(self, ctx: JobContext, prefix: str = "") -> None:
        self.ctx = ctx
        self.prefix = prefix
        self._phase: str | None = None

    def __call__(self, phase: str, fraction: float) -> None:
        self.ctx.check_stop()
        name = f"{self.prefix}{phase}"
        if name != self._phase:
            self._phase = name
            self.ctx.progress.phase(name, total=1.0)
        self.ctx.progress.update(fraction)


def held_input_v(ctx: JobContext, rate_hz: int) -> float | None:
    """The input the stage is held at between jobs, if it is initialised and the bridge holds it at
    ``rate_hz``: armed, or disarmed with that input as its safe output."""
    b = ctx.bridge
    mem = ctx.state.hysteresis_memory or {}
    cfg = getattr(b, "config", None)
    if b is None or cfg is None or not ctx.state.initialised or "u_v" not in mem \
            or int(cfg.sample_rate_hz) != rate_hz:
        return None
    phase = getattr(b, "phase", None)
    u = float(mem["u_v"])
    if phase == "armed" or (phase == "configured" and abs(cfg.safe_v - u) < 1e-9):
        return u
    return None


def bridge_opts(cfg: Config) -> dict[str, Any]:
    """The BridgeConfig fields the [bridge] section sets (the firmware enforces them)."""
    return {"slew_v_per_s": cfg.bridge.slew_v_per_s, "watchdog_s": cfg.bridge.watchdog_s}


def _session(ctx: JobContext, rate: int, hold_v: float, held: float | None, prefix: str = "") -> OpenLoopSession:
    s = ctx.config.stage
    return OpenLoopSession(ctx.bridge, rate_hz=rate, u_min_v=s.u_min_v, u_max_v=s.u_max_v, hold_v=hold_v,
                           rec=ctx.rec, progress=StepProgress(ctx, prefix),
                           chunk_s=CHUNK_SAMPLES / rate, held_v=held, bridge_opts=bridge_opts(ctx.config))


def _need_bridge(ctx: JobContext) -> Any:
    if ctx.bridge is None:
        raise DataError(f"{ctx.name}: needs a bridge")
    return ctx.bridge


def _mark(ctx: JobContext, u_v: float, y_um: float, rate: int, what: str) -> None:
    ctx.state.mark_initialised({"u_v": u_v, "y_um": y_um, "rate_hz": rate, "after": what})


# --- init -------------------------------------------------------------------------------------
def init_job(ctx: JobContext) -> dict[str, Any]:
    """Full-loop initialisation (§2.2.3, §3.2.1); leaves the stage held at init.bottom_v."""
    _need_bridge(ctx)
    rate = open_loop_rate_hz(ctx.config)
    ic = init_config(ctx.config, rate)
    with _session(ctx, rate, ic.bottom_v, held_input_v(ctx, rate)) as s:
        res = run_initialisation(s, ic)
    _mark(ctx, ic.bottom_v, res.y_bottom_um, rate, "init")
    return {"y_bottom_um": res.y_bottom_um, "y_top_um": res.y_top_um, "saturated_samples": res.saturated_samples,
            "stage_time_s": res.duration_s, "rate_hz": rate}


# --- identify ---------------------------------------------------------------------------------
def _fit_method(cfg: Config) -> str:
    return "varpro" if cfg.identify.method == "robust" else "derivative"


def _loop_from_file(path: str) -> Any:
    """A recorded outer loop: CSV (t_s, u_v, y_um) or an MCAP recorded by `identify`."""
    from piezo_hil.identification.hysteresis import load_loop_csv, load_loop_mcap
    p = Path(path)
    if not p.exists():
        raise DataError(f"identify --from: {p} does not exist")
    return load_loop_mcap(p) if p.suffix.lower() == ".mcap" else load_loop_csv(p)


def identify_job(ctx: JobContext) -> dict[str, Any]:
    """The major loop (§2.2.3) on the stage, or a recorded loop (--file CSV/MCAP); the Dahl fit (§2.4).

    On the stage it initialises first unless the stage is held initialised. The loop ends at
    its bottom; when that is the initialisation's bottom the slow descent to the bottom of the
    range wipes the memory again (§2.3.3) and, after the hold, the stage counts as initialised."""
    from piezo_hil.identification.hysteresis import fit_outer_loop, outer_loop
    cfg = ctx.config
    c = cfg.identify
    file = ctx.args.get("file")
    if file:
        ctx.progress.phase("fit", total=None)
        loop = _loop_from_file(str(file))
        fit = fit_outer_loop(loop, method=_fit_method(cfg), order=c.poly_order)
    else:
        _need_bridge(ctx)
        rate = open_loop_rate_hz(cfg)
        ic = init_config(cfg, rate)
        held = held_input_v(ctx, rate)
        with _session(ctx, rate, ic.bottom_v, held) as s:
            if held is None:
                run_initialisation(s, ic)
            if s.last_u_v != c.loop_bottom_v:
                s.play(through([c.loop_bottom_v], s.last_u_v, c.rate_v_per_s, rate), "to the loop's bottom")
            first = s.hold(1.0 / rate, "loop start")
            p = s.play(through([c.loop_top_v, c.loop_bottom_v], c.loop_bottom_v, c.rate_v_per_s, rate), "major loop")
            if c.loop_bottom_v != ic.bottom_v:
                s.play(through([ic.bottom_v], s.last_u_v, c.rate_v_per_s, rate), "back to the hold")
            settle = s.hold(ic.hold_s, "hold") if ic.hold_s > 0 else p
        with keepalive(ctx.bridge, cfg.bridge.watchdog_s):      # the stage stays held while the host works
            loop = outer_loop(np.concatenate([first.t_s, p.t_s]), np.concatenate([first.u_v, p.u_v]),
                              np.concatenate([first.y_um, p.y_um]),
                              source=f"{ctx.bridge.info.url} major loop {c.loop_bottom_v:g}..{c.loop_top_v:g} V "
                                     f"at {c.rate_v_per_s:g} V/s")
            y_end = float(np.mean(settle.y_um[-max(1, rate // 10):]))
            del first, p, settle
            if c.loop_bottom_v == ic.bottom_v:
                _mark(ctx, ic.bottom_v, y_end, rate, "identify")
            else:
                ctx.state.invalidate("the major loop did not end at the bottom of the initialisation")
            ctx.progress.phase("fit", total=None)
            fit = fit_outer_loop(loop, method=_fit_method(cfg), order=c.poly_order)
    ctx.rec.event("fit", fit.summary(), **{k: v for k, v in fit.to_dict().items() if k != "extra"})
    meta = {"fit": fit.to_dict(), "source": loop.source, "range_um": loop.range_um}
    path = Path(c.model_file)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(path, fit.params, meta=meta)
    ctx.state.model = {"params": fit.params.to_dict(), "path": str(path), "source": loop.source}
    out: dict[str, Any] = {"model_file": str(path), "source": loop.source, "range_um": loop.range_um}
    if c.dynamics and not file:
        out.update(identify_dynamics(ctx, fit.params))
    out.update({f"param_{k}": v for k, v in fit.params.to_dict().items() if isinstance(v, (int, float))})
    out.update({k: v for k, v in fit.to_dict().items() if isinstance(v, (int, float, str)) and k != "extra"})
    return out


def identify_dynamics(ctx: JobContext, params: DahlParams | None = None) -> dict[str, Any]:
    """§3.2.2's step and §3.3.1's k_u on the stage, saved with the ARC configuration built from them
    to identify.controller_file (and kept in the state, ``model.dynamics``).

    The step is a 2 V step from the initialised state at 0 V, recorded at 50 kHz; k_u the chord
    slope of a slow loop of the trajectory's span from trajectory.start_v (``loop_slope``). Each
    starts from its own full-loop initialisation; afterwards the stage counts as not initialised."""
    from piezo_hil.identification.dynamics import (Identification, loop_slope, save_controller_config,
                                                   step_response)
    from .build import arc_config, build_trajectory, trajectory_span_um
    from .track import StartConfig, full_loop_initialise
    cfg = ctx.config
    b = _need_bridge(ctx)
    s = cfg.stage
    rate = open_loop_rate_hz(cfg)
    ic = init_config(cfg, rate)
    traj = build_trajectory(cfg)
    span = trajectory_span_um(traj)
    start_v = cfg.trajectory.start_v
    ctx.state.invalidate("the dynamics identification moved the stage")
    if b.phase == "armed":
        b.disarm()
    ctx.progress.phase("dynamics: initialisation before the step", total=None)
    full_loop_initialise(b, ic, StartConfig(start_v=0.0, hold_s=1.0, rate_v_per_s=ic.rate_v_per_s), rate_hz=rate,
                         u_min_v=s.u_min_v, u_max_v=s.u_max_v, progress=StepProgress(ctx, "dynamics: "),
                         bridge_opts=bridge_opts(cfg))
    ctx.check_stop()
    fit, t, y = step_response(b, start_v=0.0, rate_hz=50_000, u_min_v=s.u_min_v, u_max_v=s.u_max_v)
    ctx.rec.event("fit", f"step: a = {fit.fast_fraction:.3f}, τ1 = {fit.tau1_s * 1e6:.0f} µs, "
                         f"τ2 = {fit.tau2_s * 1e3:.2f} ms, delay {fit.delay_s * 1e6:.0f} µs", **fit.as_dict())
    ctx.progress.phase("dynamics: initialisation before the loop", total=None)
    full_loop_initialise(b, ic, StartConfig(start_v=start_v, hold_s=1.0, rate_v_per_s=ic.rate_v_per_s),
                         rate_hz=rate, u_min_v=s.u_min_v, u_max_v=s.u_max_v,
                         progress=StepProgress(ctx, "dynamics: "), bridge_opts=bridge_opts(cfg))
    ctx.check_stop()
    ku = loop_slope(b, span, start_v, u_min_v=s.u_min_v, u_max_v=s.u_max_v)
    ident = Identification(fit, ku.ku_um_per_v)
    path = Path(cfg.identify.controller_file)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(ident.as_dict(), span_um=span, start_v=start_v, controller_type=cfg.controller.type)
    save_controller_config(path, arc_config(cfg, traj, params, ident), meta)
    m = dict(ctx.state.model or {})
    m["dynamics"] = ident.as_dict()
    ctx.state.model = m
    return {"controller_file": str(path), "step_fast_fraction": fit.fast_fraction, "step_tau1_s": fit.tau1_s,
            "step_tau2_s": fit.tau2_s, "step_delay_s": fit.delay_s, "ku_um_per_v": ku.ku_um_per_v,
            "ku_span_um": span}


def model_params(ctx: JobContext, required: bool = True) -> DahlParams | None:
    """The identified model: the one the state holds, else identify.model_file."""
    m = ctx.state.model
    if m and isinstance(m.get("params"), dict):
        return DahlParams.from_dict(m["params"])
    path = Path(ctx.config.identify.model_file)
    if path.exists():
        params = load_model(path).params
        ctx.state.model = dict(m or {}, params=params.to_dict(), path=str(path), source="model file")
        return params
    if required:
        raise DataError(f"{ctx.name}: no identified hysteresis model: run `piezo-hil identify` first "
                        f"(it saves {path}, set identify.model_file to use another)")
    return None


def identification(ctx: JobContext) -> Any:
    """The identified dynamics (step fit, k_u) for the controller: the one the state holds (an
    identification this service ran), else the ``identification`` of identify.controller_file
    when that file exists, else None (the thesis's θ̂(0), feedforward at y_d)."""
    from piezo_hil.identification.dynamics import Identification, load_controller_config
    m = ctx.state.model or {}
    if isinstance(m.get("dynamics"), dict):
        return Identification.from_dict(m["dynamics"], "state: model.dynamics")
    path = Path(ctx.config.identify.controller_file)
    if not path.exists():
        return None
    _cfg, ident = load_controller_config(path)
    return Identification.from_dict(ident, f"controller config {path}: 'identification'")


# --- validate, feedforward ----------------------------------------------------------------------
def _pseudo_static_step(ctx: JobContext) -> tuple[Any, DahlParams, Config, int]:
    """What validate and feedforward start from: the bridge (disarmed), the identified model,
    the config and their rate."""
    b = _need_bridge(ctx)
    params = model_params(ctx)
    if b.phase == "armed":
        b.disarm()
    return b, params, ctx.config, pseudo_static_rate_hz(ctx.config)


def validate_job(ctx: JobContext) -> dict[str, Any]:
    """The §2.5 experiments with the identified model; each initialises unless it tests not doing so."""
    from .validation import ValidationConfig, validate
    b, params, cfg, rate = _pseudo_static_step(ctx)
    vc = ValidationConfig(rate_v_per_s=cfg.identify.rate_v_per_s, bottom_v=cfg.identify.loop_bottom_v,
                          top_v=cfg.identify.loop_top_v, init=init_config(cfg, rate))
    names = tuple(ctx.args["experiments"]) if ctx.args.get("experiments") else None
    ctx.state.invalidate("validation played minor loops")
    res = validate(b, params, vc, names=names, rec=ctx.rec, progress=StepProgress(ctx))
    out: dict[str, Any] = {}
    for name, r in res.items():
        out[f"{name}_before_pct"] = r.before_pct
        out[f"{name}_after_pct"] = r.after_pct
    return out


def feedforward_job(ctx: JobContext) -> dict[str, Any]:
    """Open-loop triangles through the inverse model (§2.6), from the initialised state."""
    from .feedforward import FeedforwardConfig, feedforward
    b, params, cfg, rate = _pseudo_static_step(ctx)
    f = cfg.feedforward
    fc = FeedforwardConfig(span_um=f.span_um, speeds_um_s=tuple(f.speeds_um_s), ramps=f.ramps,
                           init=init_config(cfg, rate))
    ctx.state.invalidate("feedforward moved the stage")
    res = feedforward(b, params, fc, with_init=(True,), rec=ctx.rec, progress=StepProgress(ctx))
    return {f"{r.speed_um_s:g}um_s_max_error_um": r.max_error_um for r in res}


# --- track ------------------------------------------------------------------------------------
def tracking_duration_s(cfg: Config, traj: Any) -> float:
    t = cfg.trajectory
    if traj.period_s is not None:
        return t.periods * traj.period_s
    return t.periods / t.frequency_hz


def track_job(ctx: JobContext) -> dict[str, Any]:
    """Closed-loop tracking of [trajectory] with [controller] (ch. 3-4) at the servo rate."""
    from .build import build_controller, build_trajectory
    from .track import StartConfig, track
    b = _need_bridge(ctx)
    cfg = ctx.config
    rate = int(servo_rate_hz(cfg))
    traj = build_trajectory(cfg)
    needs_model = cfg.controller.type == "arc_dahl" or (cfg.controller.type == "smc"
                                                          and cfg.controller.smc.inverse == "dahl")
    params = model_params(ctx, required=cfg.controller.type == "arc_dahl") if needs_model else None
    ident = identification(ctx) if cfg.controller.type.startswith("arc") else None
    ctrl = build_controller(cfg, traj, params, ident)
    held = held_input_v(ctx, rate)
    init = None if held is not None else init_config(cfg, rate)
    start = StartConfig(start_v=cfg.trajectory.start_v, hold_s=1.0,
                        rate_v_per_s=cfg.init.rate_v_per_s)
    n_total = [1]

    def hook(k: int, n: int) -> None:
        ctx.check_stop()
        if k == 0:
            n_total[0] = n
            ctx.progress.phase("tracking", total=float(n))
        ctx.progress.update(float(k))
        changes = ctx.live.poll()
        if changes:
            _apply_live(ctx, ctrl, changes, k / rate)

    ctx.state.invalidate("tracking moved the stage")   # until it ends well and says where it is
    s = cfg.stage
    res = track(b, ctrl, traj, rate_hz=rate, duration_s=tracking_duration_s(cfg, traj), initialise=init,
                u_min_v=s.u_min_v, u_max_v=s.u_max_v, anchor=True, anchor_offset_um=cfg.trajectory.offset_um,
                rec=ctx.rec, start=start, held_v=held, progress=StepProgress(ctx, "lead-in: "), hook=hook,
                bridge_opts=bridge_opts(cfg))
    ctx.progress.update(float(n_total[0]))
    theta = getattr(ctrl, "theta", ())
    ctx.state.controller_state = {"type": cfg.controller.type, "theta": list(theta)}
    out: dict[str, Any] = {"controller": cfg.controller.type, "trajectory": traj.name, "rate_hz": rate,
                           "ticks": int(res.u_v.size), "y0_um": res.y0_um,
                           "initialised_first": init is not None,
                           "identified_dynamics": ident is not None and ident.step is not None}
    for which, m in res.metrics.items():
        for k, v in m.as_dict().items():
            out[f"{which}_{k}"] = v
    return out


def _apply_live(ctx: JobContext, ctrl: Any, changes: dict[str, Any], t_s: float) -> None:
    gains = {"controller.k": "k", "controller.epsilon": "eps", "controller.d_max": "d_max",
             "controller.gamma": "gamma"}
    applied = {gains[k]: v for k, v in changes.items() if k in gains}
    if applied and hasattr(ctrl, "set_gains"):
        ctrl.set_gains(**applied)
        ctx.rec.event("config", "live gain change applied", t_s=t_s, **{k: v for k, v in applied.items()})
    rest = {k: v for k, v in changes.items() if k not in gains or not hasattr(ctrl, "set_gains")}
    if rest:
        ctx.rec.event("config", "live change not applied to this run (the reference is checked before it "
                                "starts); it applies to the next run", t_s=t_s, **rest)


# --- run without a bridge -------------------------------------------------------------------------
def report_job(ctx: JobContext) -> dict[str, Any]:
    """Tracking indices and figures of recorded MCAP runs (telemetry.report)."""
    from piezo_hil.telemetry.report import render_report
    inputs: list[Path] = []
    for item in ctx.args.get("inputs") or []:
        p = Path(item)
        if p.is_dir():
            inputs.extend(sorted(p.glob("*.mcap")))
        elif p.exists():
            inputs.append(p)
        else:
            raise DataError(f"report: {p} does not exist")
    if not inputs:
        raise DataError("report: no MCAP files found in the inputs")
    out_dir = Path(ctx.args.get("out") or "report")
    out: dict[str, Any] = {"runs": len(inputs), "out": str(out_dir)}
    for i, p in enumerate(inputs):
        ctx.check_stop()
        ctx.progress.phase(f"report {p.name}", total=float(len(inputs)))
        sub = out_dir / p.stem if len(inputs) > 1 else out_dir
        summary, figs, m = render_report(p, sub)
        key = p.stem if len(inputs) > 1 else "run"
        out[f"{key}_summary"] = str(summary)
        out[f"{key}_figures"] = len(figs)
        if m is not None:
            for k, v in asdict(m).items() if hasattr(m, "__dataclass_fields__") else []:
                if isinstance(v, (int, float)):
                    out[f"{key}_{k}"] = v
        ctx.progress.update(float(i + 1))
    return out


def replay_job(ctx: JobContext) -> dict[str, Any]:
    """A recorded run into Rerun: recording.rerun = save (rerun_target .rrd), connect or spawn."""
    from piezo_hil.telemetry.replay import load_run, replay_to_rerun
    path = str(ctx.args.get("input"))
    if not Path(path).exists():
        raise DataError(f"replay: {path} does not exist")
    r = ctx.config.recording
    if r.rerun == "off":
        run = load_run(path)
        return {"run": run.name, "samples": run.n, "events": len(run.events), "finished": run.finished,
                "note": "no Rerun destination: give --rerun save:PATH.rrd, connect[:URL] or spawn"}
    kw: dict[str, Any] = {"save": r.rerun_target} if r.rerun == "save" else \
        {"connect_url": r.rerun_target or None} if r.rerun == "connect" else {"spawn": True}
    if r.rerun == "connect" and not r.rerun_target:
        kw = {"connect_url": "rerun+http://127.0.0.1:9876/proxy"}
    s = replay_to_rerun(path, **kw)
    return {"run": s.name, "samples": s.samples, "events": s.events, "rerun": r.rerun,
            "target": str(kw.get("save") or kw.get("connect_url") or "viewer")}


def twin_inspect_job(ctx: JobContext) -> dict[str, Any]:
    """The twin's parameter file and its major loop after a quick initialisation (1 V/s, 1 kHz)."""
    from firmware_sim import twin as twin_mod
    from piezo_hil.hal import open_bridge
    name = str(ctx.args.get("twin") or "p753_e501")
    params = twin_mod.load_twin_params(name)
    describe = getattr(twin_mod, "describe_params", None)
    out: dict[str, Any] = {"twin": name}
    if callable(describe):
        out["parameters"] = describe(params)
    elif hasattr(params, "__dataclass_fields__"):
        out.update(_flatten(asdict(params)))
    ctx.progress.phase("major loop on the twin", total=None)
    fs = 1000
    b = open_bridge(f"twin://?twin={name}" if "/" not in name and not name.endswith(".toml") else "twin://")
    try:
        with OpenLoopSession(b, rate_hz=fs, hold_v=-2.0) as s:
            init = run_initialisation(s, InitConfig(rate_v_per_s=1.0, hold_s=1.0, sample_rate_hz=fs))
            up = s.play(through([7.0], -2.0, 1.0, fs), "ascending")
            down = s.play(through([-2.0], 7.0, 1.0, fs), "descending")
    finally:
        b.close()
    gap = np.interp(up.u_v, down.u_v[::-1], down.y_um[::-1]) - up.y_um
    out.update({"init_top_um": init.y_top_um, "init_saturated_samples": init.saturated_samples,
                "loop_at_-2V_um": init.y_bottom_um, "loop_at_7V_um": float(up.y_um[-1]),
                "loop_max_gap_um": float(np.max(gap)),
                "loop_gap_pct": float(100 * np.max(gap) / (up.y_um[-1] - init.y_bottom_um))})
    return out


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float, str, bool)):
            out[f"{prefix}{k}"] = v
        elif isinstance(v, (list, tuple)) and len(v) <= 8:
            out[f"{prefix}{k}"] = str(list(v))
    return out


def twin_serve_job(ctx: JobContext) -> dict[str, Any]:
    """Serve the emulated bridge on a pty or a TCP port until stopped (Ctrl-C, SIGTERM).

    The first line on stdout is the path or the port (as ``python -m firmware_sim serve``)."""
    import sys

    from firmware_sim.firmware import make_device
    from firmware_sim.serve import serve_pty, serve_tcp
    a = ctx.args
    dev = make_device(twin=str(a.get("twin") or "p753_e501"), seed=int(a.get("seed") or 0),
                      realtime=bool(a.get("realtime")))

    def ready(where: object) -> None:
        print(where, file=sys.stdout, flush=True)

    if a.get("pty"):
        stats = serve_pty(dev, on_ready=ready, stop=ctx.stop.is_set)
    else:
        stats = serve_tcp(dev, port=int(a.get("tcp") or 0), on_ready=ready, stop=ctx.stop.is_set)
    return {k: v for k, v in vars(stats).items() if isinstance(v, (int, float, str))}


def register_all(reg: Any) -> None:
    """Wire every job of this package into a JobRegistry (piezo_hil.jobs.default_registry)."""
    from .bench_job import bench_job
    reg.register("init", init_job)
    reg.register("identify", identify_job)
    reg.register("validate", validate_job)
    reg.register("feedforward", feedforward_job)
    reg.register("track", track_job)
    reg.register("bench", bench_job)
    reg.register("report", report_job)
    reg.register("replay", replay_job)
    reg.register("twin-inspect", twin_inspect_job)
    reg.register("twin-serve", twin_serve_job)


__all__ = ["init_job", "identify_job", "validate_job", "feedforward_job", "track_job", "report_job",
           "replay_job", "twin_inspect_job", "twin_serve_job", "register_all", "open_loop_rate_hz",
           "model_params", "StepProgress"]

