#!/usr/bin/env python3
"""Tracking results on the twin, beside the thesis's figures (a first cut of the benchmark).

Each row starts from a fresh twin, a full-loop initialisation at the tracking rate, and
tracks for 20 periods through the Bridge (twin://). Errors in nm on the measured position
(what the thesis reports) and on the twin's true position.

    PYTHONPATH=. python scripts/track_twin.py [--init thesis|quick] [--rows NAME,...]

--init thesis: 0 → 10 → -2 V at 0.1 V/s, 10 s hold (slow: minutes at 50 kHz);
--init quick:  the same at 10 V/s with a 0.5 s hold.
The sensor-noise floor for e_F is measured the same way: the stage held still after
initialisation, max |y - mean y| over two periods' worth of samples, mean over windows.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from piezo_hil.control.arc import ARC, ARCConfig
from piezo_hil.control.harmonic import arc_displacement_harmonics, arc_time_harmonics
from piezo_hil.control.pid import PID, PIDConfig
from piezo_hil.control.smc import SlidingModeFF, SMCConfig
from piezo_hil.hal import BridgeConfig, open_bridge
from piezo_hil.procedures.initialise import InitConfig
from piezo_hil.procedures.track import StartConfig, full_loop_initialise, track
from piezo_hil.trajectories import PseudoTriangle, Sine, Trajectory


@dataclass
class Row:
    name: str
    make: Callable[[], object]
    traj: Trajectory
    rate_hz: int
    thesis: tuple[float | None, float | None, float | None]   # e_M, L2, e_F (nm)
    start_v: float = 0.0
    anchor_offset_um: float = 0.0


def lead(rate_v_per_s: float = 0.1, hold_s: float = 10.0, start_v: float = 0.0) -> tuple[InitConfig, StartConfig]:
    """The initialisation at ``rate_v_per_s`` with its hold, then the way to ``start_v`` at the
    same rate (held for at most 1 s): the two configs track() and full_loop_initialise() take."""
    return (InitConfig(rate_v_per_s=rate_v_per_s, hold_s=hold_s),
            StartConfig(start_v=start_v, hold_s=min(hold_s, 1.0), rate_v_per_s=rate_v_per_s))


def lead_kw(rate_v_per_s: float = 0.1, hold_s: float = 10.0, start_v: float = 0.0) -> dict[str, object]:
    init, start = lead(rate_v_per_s, hold_s, start_v)
    return {"initialise": init, "start": start}


def twin_tuned_harmonics(freq_hz: float, hs: tuple[int, ...] = (1, 2, 3, 4, 5), k: float = 6000.0,
                         g_h: float = 3e5, g13: tuple[float, ...] = (4.0, 4e5, 4e5, 2e6),
                         identified: bool = False, span_um: float = 2.4) -> ARC:
    """Time harmonics including even ones (the twin's loop is asymmetric, so 200 Hz dominates the
    error of a 100 Hz sine), slower adaptation than §4.5.1 (whose harmonic gain 2e6 oscillates
    near 920 Hz on the twin)."""
    m = len(hs)
    cfg = ARCConfig.thesis_ch4(hs)
    cfg = cfg.with_(k=k, gamma=tuple(g13) + (g_h,) * (2 * m),
                    theta_min=cfg.theta_min[:4] + (-500.0,) * (2 * m), theta_max=cfg.theta_max[:4] + (500.0,) * (2 * m))
    if identified:
        cfg = with_identified_theta0(cfg, span_um)
    return arc_time_harmonics(freq_hz, hs, cfg)


def displacement_9um() -> ARC:
    """§4.6 with Γ scaled by (2.4/9)² for the larger regressor (the thesis's Γ is for 2.4 µm)."""
    s = (2.4 / 9.0) ** 2
    base = ARCConfig.thesis_ch4((1,))
    g = base.gamma
    cfg = base.with_(gamma=(g[0] * s, g[1] * s, g[2] * s, g[3], 2e5, 2e5))
    return arc_displacement_harmonics(18.0, cfg=cfg)


def identified_dahl_params(seed: int = 1):  # type: ignore[no-untyped-def]
    """The extended Dahl model of this twin, fitted (variable projection) on its major loop
    -2 → 7 → -2 V at 0.1 V/s after a full-loop initialisation, recorded at 1 kHz."""
    from piezo_hil.identification.hysteresis import fit_outer_loop, outer_loop

    fs = 1000
    b = open_bridge(f"twin://?seed={seed}")
    full_loop_initialise(b, *lead(start_v=-2.0), rate_hz=fs)
    b.configure(BridgeConfig(sample_rate_hz=fs, safe_v=-2.0))
    b.arm()
    u = np.concatenate([np.linspace(-2.0, 7.0, 90_001), np.linspace(7.0, -2.0, 90_001)[1:]])
    y = b.stream(u).y_um
    b.disarm()
    b.close()
    return fit_outer_loop(outer_loop(np.arange(u.size) / fs, u, y, "twin major loop")).params


def identified_step_fit(seed: int = 1):  # type: ignore[no-untyped-def]
    """§3.2.2's 2 V step on this twin from the (quick) initialised state at 0 V, fitted."""
    from piezo_hil.identification.dynamics import step_response

    b = open_bridge(f"twin://?seed={seed}")
    full_loop_initialise(b, *lead(rate_v_per_s=10.0, hold_s=0.5), rate_hz=50_000)
    fit, _, _ = step_response(b)
    b.close()
    return fit


def arc_dahl_10um(dynamics: bool = True) -> ARC:
    """§3.5: ARC + Dahl disturbance feedforward, Γ scaled for 10 µm (see :func:`arc_dahl_span`)."""
    return arc_dahl_span(10.0, dynamics)


def arc_dahl_span(span_um: float, dynamics: bool = True):  # type: ignore[no-untyped-def]
    """§3.5: ARC + Dahl disturbance feedforward. With the hysteresis fed forward the slope the
    ARC sees is the model's k, so the bounds come from ku = (0.7, 1.2)·k (§3.4.1's way); Γ is
    scaled by (2.4/span)² for the larger regressor. With ``dynamics`` the model is driven at
    the hysteresis output g_d = H⁻¹ y_d of the identified step dynamics (StageDynamicsInverse);
    without, at y_d itself."""
    from piezo_hil.control.arc import ARCFeedforward, DisturbanceFeedforward, StageDynamicsInverse
    from piezo_hil.identification.dynamics import PhysicalRanges, arc_config_from_ranges
    from piezo_hil.models.dahl import DahlModel

    p = _dahl_cache.get("p") or _dahl_cache.setdefault("p", identified_dahl_params())
    fit = _dahl_cache.get("step") or _dahl_cache.setdefault("step", identified_step_fit())
    cfg = arc_config_from_ranges(PhysicalRanges(ku=(0.7 * p.k, 1.2 * p.k), offset=1.0))
    s = min(1.0, (2.4 / span_um) ** 2)
    g = cfg.gamma
    cfg = cfg.with_(gamma=(g[0] * s, g[1] * s, g[2] * s, g[3]))
    model = DahlModel(p)
    model.reset_initialised()           # the state the full-loop initialisation leaves
    dyn = StageDynamicsInverse.from_step_fit(fit) if dynamics else None
    return ARCFeedforward(cfg, DisturbanceFeedforward.from_dahl(model), dynamics=dyn)


def with_identified_theta0(cfg: ARCConfig, span_um: float, start_v: float = 0.0) -> ARCConfig:
    """θ̂1..θ̂3(0) from the identified step (b0, τ) and k_u, the chord slope of a quasi-static loop
    of the trajectory's span from its start input (§3.3.1's definition of k_u), both measured on
    a fresh twin after a full-loop initialisation; clamped to the bounds."""
    from piezo_hil.identification.dynamics import loop_slope
    from piezo_hil.identification.dynamics import with_identified_theta0 as identified

    fit = _dahl_cache.get("step") or _dahl_cache.setdefault("step", identified_step_fit())
    key = f"ku {span_um} {start_v}"
    if key not in _dahl_cache:
        b = open_bridge("twin://?seed=1")
        full_loop_initialise(b, *lead(rate_v_per_s=10.0, hold_s=0.5, start_v=start_v), rate_hz=1000)
        _dahl_cache[key] = loop_slope(b, span_um, start_v).ku_um_per_v
        b.close()
    return identified(cfg, fit, _dahl_cache[key])  # type: ignore[arg-type]


def ch4_scaled(freq_hz: float, hs: tuple[int, ...] = (1, 3, 5), span_um: float = 2.4) -> ARC:
    """§4.5.1's settings with θ̂(0) identified and k, Γ scaled by θ̂1(0)/1.6: eq. 3.23's error
    dynamics (k/θ1, γ/θ1) as the thesis chose them for θ1 = 1.6, kept at the identified θ1."""
    cfg = with_identified_theta0(ARCConfig.thesis_ch4(hs), span_um)
    r = cfg.theta0[0] / 1.6
    return arc_time_harmonics(freq_hz, hs, cfg.with_(k=cfg.k * r, gamma=tuple(g * r for g in cfg.gamma)))


_dahl_cache: dict[str, object] = {}
_opts: dict[str, bool] = {"rest": True}


def table_3_3(init: InitConfig, only: str = "") -> None:
    """Table 3.2's profiles with ARC + Dahl FF at 50 kHz: max error in % of range and MSE (µm²)."""
    from piezo_hil.trajectories import table_3_2

    thesis = {"a": (1.1, 3.7e-5), "b": (0.76, 4.0e-5), "c": (2.4, 1.1e-4), "d": (1.9, 5.5e-5),
              "e": (4.2, 1.8e-5), "f": (3.0, 7.0e-5)}
    bj = {"a": (1.04, 0.03), "b": (0.84, 0.02), "c": (1.40, 0.03), "d": (1.16, 0.02), "e": (2.32, 0.07),
          "f": (1.83, 0.03)}
    periods = {"a": 4, "b": 2, "c": 10, "d": 5, "e": 20, "f": 10}
    print(f"{'Table 3.3 profile':20s} | {'B&J max% / MSE':16s} | {'thesis max% / MSE':18s} | "
          f"{'twin max% / MSE (measured)':28s} | {'(true)':18s}")
    for key in [k for k in "abcdef" if not only or k in only]:
        traj = table_3_2(key)
        t0 = time.perf_counter()
        b = open_bridge("twin://?seed=1")
        try:
            span = float(np.ptp(traj.evaluate(np.linspace(0, traj.period_s or 1.0, 20_001))[0]))
            res = track(b, offset_at_rest(arc_dahl_span(span), _opts["rest"]), traj, rate_hz=50_000, periods=periods[key],
                        **lead_kw(init.rate_v_per_s, init.hold_s, -2.0),
                        anchor_offset_um=1.5)  # type: ignore[arg-type]
            m, t = res.metrics["measured"], res.metrics["true"]
            out = f"{m.max_error_pct:8.2f} / {m.mse_um2:9.2e}      | {t.max_error_pct:5.2f} / {t.mse_um2:8.2e}"
        except Exception as exc:
            out = f"failed: {type(exc).__name__}: {str(exc)[:40]}"
        finally:
            b.close()
        print(f"({key}) {periods[key]:2d} periods        | {bj[key][0]:5.2f} / {bj[key][1]:7.2g}  | "
              f"{thesis[key][0]:5.2f} / {thesis[key][1]:8.2g}  | {out}  ({time.perf_counter() - t0:.0f} s)", flush=True)


def arc_10um() -> ARC:
    s = (2.4 / 10.0) ** 2
    cfg = ARCConfig.thesis_ch3()
    g = cfg.gamma
    return ARC(cfg.with_(gamma=(g[0] * s, g[1] * s, g[2] * s, g[3])))


ROWS = [
    Row("ARC, 2.4 um 100 Hz sine, 50 kHz (Table 3.1)", lambda: ARC(ARCConfig.thesis_ch3()),
        Sine(2.4, 100.0), 50_000, (50.4, 7.08, 10.3)),
    Row("  same, θ̂(0) identified (step fit, k_u of the loop)",
        lambda: ARC(with_identified_theta0(ARCConfig.thesis_ch3(), 2.4)),
        Sine(2.4, 100.0), 50_000, (50.4, 7.08, 10.3)),
    Row("ARC + time harmonics 1,3,5, same sine, 10 kHz (§4.5.2)", lambda: arc_time_harmonics(100.0),
        Sine(2.4, 100.0), 10_000, (33.6, 4.36, 3.07)),
    Row("  same, harmonics 1..5, twin-tuned", lambda: twin_tuned_harmonics(100.0),
        Sine(2.4, 100.0), 10_000, (33.6, 4.36, 3.07)),
    Row("  same, twin-tuned, θ̂(0) identified", lambda: twin_tuned_harmonics(100.0, identified=True),
        Sine(2.4, 100.0), 10_000, (33.6, 4.36, 3.07)),
    Row("  1,3,5, θ̂(0) identified, k and Γ scaled by θ̂1(0)/1.6", lambda: ch4_scaled(100.0),
        Sine(2.4, 100.0), 10_000, (33.6, 4.36, 3.07)),
    Row("ARC + time harmonics 1,3,5, 50 Hz pseudo-triangle, 10 kHz", lambda: arc_time_harmonics(50.0),
        PseudoTriangle(2.4, 50.0), 10_000, (None, None, 7.22)),
    Row("  same, harmonics 1..9, twin-tuned",
        lambda: twin_tuned_harmonics(50.0, tuple(range(1, 10)), k=8000.0, g_h=1e5),
        PseudoTriangle(2.4, 50.0), 10_000, (None, None, 7.22)),
    Row("  same, harmonics 1..9, twin-tuned, θ̂(0) identified",
        lambda: twin_tuned_harmonics(50.0, tuple(range(1, 10)), k=8000.0, g_h=1e5, identified=True,
                                     span_um=PseudoTriangle(2.4, 50.0).span_um),
        PseudoTriangle(2.4, 50.0), 10_000, (None, None, 7.22)),
    Row("ARC + displacement harmonic 1, 9 um 100 Hz sine, 10 kHz", displacement_9um,
        Sine(9.0, 100.0), 10_000, (None, None, 23.0), start_v=-2.0, anchor_offset_um=1.5),
    Row("ARC + Dahl FF, 10 um 100 Hz sine, 50 kHz (§3.5.1)", arc_dahl_10um,
        Sine(10.0, 100.0), 50_000, (None, None, 16.0), start_v=-2.0, anchor_offset_um=1.5),
    Row("  same, FF driven at y_d (no dynamics inverse)", lambda: arc_dahl_10um(False),
        Sine(10.0, 100.0), 50_000, (None, None, 16.0), start_v=-2.0, anchor_offset_um=1.5),
    Row("  ARC alone, same 10 um sine", arc_10um,
        Sine(10.0, 100.0), 50_000, (None, None, None), start_v=-2.0, anchor_offset_um=1.5),
    Row("PID + notch (baseline), 2.4 um 100 Hz sine, 50 kHz", lambda: PID(PIDConfig()),
        Sine(2.4, 100.0), 50_000, (None, None, None)),
    Row("SMC + linear inverse (baseline), same, 50 kHz", lambda: SlidingModeFF(SMCConfig(g_um_per_v=1.1)),
        Sine(2.4, 100.0), 50_000, (None, None, None)),
]


def noise_floor_nm(init: InitConfig, rate_hz: int, period_s: float, seed: int = 1) -> float:
    """The floor measured as the benchmark does (piezo_hil.bench.noise_floor_nm), after this script's
    initialisation on a fresh twin."""
    from piezo_hil.bench import noise_floor_nm as floor

    b = open_bridge(f"twin://?seed={seed}")
    full_loop_initialise(b, *lead(init.rate_v_per_s, init.hold_s, 0.0), rate_hz=rate_hz)
    return floor(b, rate_hz, 0.0, period_s, bridge_opts={})


def offset_at_rest(ctrl: object, on: bool) -> object:
    """θ̂4(0) from the start point (ARCConfig.theta4_at_rest) for every ARC variant: the twin's
    sensor reads -0.5 µm at 0 V after initialisation (-3.06 µm at -2 V), where θ̂(0) = [1.6, 600,
    600, 0] puts the design model's rest at y = u. ``ARC.reset`` reads this field (and theta0)
    from ``ctrl.cfg``; the gains and bounds are copied at construction, so only these two may be
    changed this way."""
    if isinstance(ctrl, ARC):
        ctrl.cfg = ctrl.cfg.with_(theta4_at_rest=on)
    return ctrl


def fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--init", choices=("thesis", "quick"), default="quick")
    ap.add_argument("--rows", default="", help="comma-separated substrings of row names")
    ap.add_argument("--periods", type=float, default=20.0)
    ap.add_argument("--table33", action="store_true", help="run Table 3.2's profiles (ARC + Dahl FF) instead")
    ap.add_argument("--theta4", choices=("rest", "zero"), default="rest",
                    help="θ̂4(0): at rest at the start point (default) or the thesis's 0")
    a = ap.parse_args()
    _opts["rest"] = a.theta4 == "rest"
    base = InitConfig() if a.init == "thesis" else InitConfig(rate_v_per_s=10.0, hold_s=0.5)
    if a.table33:
        table_3_3(base, a.rows)
        return
    print(f"initialisation: {a.init}; {a.periods:g} periods per row; errors in nm")
    print(f"{'case':58s} | {'thesis e_M / L2 / e_F':22s} | {'measured e_M / L2 / e_F':24s} | {'true e_M / L2 / e_F':22s}")
    for r in ROWS:
        if a.rows and not any(s.strip() in r.name for s in a.rows.split(",")):
            continue
        kw = lead_kw(base.rate_v_per_s, base.hold_s, r.start_v)
        t0 = time.perf_counter()
        b = open_bridge("twin://?seed=1")
        try:
            res = track(b, offset_at_rest(r.make(), _opts["rest"]), r.traj, rate_hz=r.rate_hz, periods=a.periods, **kw,
                        anchor_offset_um=r.anchor_offset_um)  # type: ignore[arg-type]
            m, t = res.metrics["measured"], res.metrics["true"]
            meas = f"{m.e_M_nm:6.1f} / {m.L2_nm:6.2f} / {m.e_F_nm:6.2f}"
            true = f"{t.e_M_nm:6.1f} / {t.L2_nm:6.2f} / {t.e_F_nm:6.2f}"
        except Exception as exc:  # a row that fails is reported, the others still run
            meas, true = f"failed: {type(exc).__name__}", str(exc)[:40]
        finally:
            b.close()
        th = " / ".join(fmt(v) for v in r.thesis)
        print(f"{r.name:58s} | {th:22s} | {meas:24s} | {true:22s}  ({time.perf_counter() - t0:.0f} s)", flush=True)
    for fs in (50_000, 10_000):
        print(f"sensor-noise floor for e_F at {fs // 1000} kHz (two 100 Hz periods, stage held): "
              f"{noise_floor_nm(InitConfig(rate_v_per_s=base.rate_v_per_s, hold_s=base.hold_s), fs, 0.01):.2f} nm")


if __name__ == "__main__":
    main()
