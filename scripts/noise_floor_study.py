#!/usr/bin/env python3
"""Is the harmonic row at the noise floor? §4.5.2's 2.4 µm 100 Hz sine at 10 kHz, over seeds.

    PYTHONPATH=. python scripts/noise_floor_study.py                    # seeds 1-8, 2 processes
    PYTHONPATH=. python scripts/noise_floor_study.py --seeds 1-16 --rows all --init quick

Three parts:

1. The sensor noise (seed 1): a 10 s open-loop record of the stage held after the initialisation,
   drift removed (a 20 ms running mean): σ, the power spectral density in bands (Welch) against the
   2σ²/fs of white noise at the loop rate, and the autocorrelation at a few lags.
2. The linearised loop of the row's controller held still (``piezo_hil.control.loop``: the ARC at
   θ̂(0) with θ̂2..θ̂4 adapting and the resonators turned by ψ_n) around two plants: the twin's exact
   discretised dynamics (``scripts/arc_loop_margin.py``) and the identified step fit, each at the
   row's k_u and at the small-signal slope measured at the hold point (35 mV, 20 Hz). Printed:
   √mean|S|² (= RMS(S·n)/RMS(n) for white n), mean ln|S| (Bode's integral over π: 0), the peak of
   |S|, and the ratio of the e_F statistic (max |·| over two periods, mean over windows) of S-shaped
   against white noise (Monte Carlo), i.e. the closed-loop floor the open-loop one predicts.
3. Over the seeds, each seed a whole bench context of its own (identification, initialisation),
   one process per seed (``--jobs``): the row's e_M / L2 / e_F as the benchmark runs it; the
   open-loop floor (``bench.noise_floor_nm``); the closed-loop floor (``bench.closed_loop_floor``:
   the row's controller holding the sine's start point; e_F of the hold and its mean over windows);
   the RMS of the open-loop noise, of the hold's error and of the row's aperiodic error (the last 10
   periods minus their mean period); and the noise the loop leaves *while tracking*: the row run
   again from the same twin state (the initialisation is open loop, so the state does not depend on
   the noise) with the same controller but another draw of the noise (``bench.partner_bridge``, twin
   seed + 1000), and d = (e_a - e_b)/√2 (``bench.tracking_noise``), which holds the noise's part of e
   and none of the periodic residual. Then mean, min and max over the seeds.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from piezo_hil import bench as B  # noqa: E402

FS = 10_000
PERIOD_S = 0.01


def _tuned(name: str, **changes: Any) -> B.Row:
    from dataclasses import replace
    return B.Row(B.T452, name, B.arc_time_twin(100.0, replace(B.TWIN_HARMONICS, **changes)), B.Sine(2.4, 100.0), FS,
                 closed_floor=True)


def sweep_rows() -> list[B.Row]:
    """Variants of the twin-tuned row (``HarmonicTuning``): what adds noise while tracking."""
    g = B.TWIN_HARMONICS.gamma_theta
    out = [_tuned("bench default")]
    for name, gt in (("Γ1 0", (0.0,) + g[1:]), ("Γ1 1", (1.0,) + g[1:]), ("Γ1 2", (2.0,) + g[1:]),
                     ("Γ1..3 0", (0.0, 0.0, 0.0, g[3])), ("Γ2,3 2e5", (g[0], 2e5, 2e5, g[3])),
                     ("γ4 1e6", g[:3] + (1e6,)), ("Γ1..3 ½", (2.0, 2e5, 2e5, g[3]))):
        out.append(_tuned(name, gamma_theta=gt))
    for gh in (1e5, 3e5, 5e5):
        out.append(_tuned(f"Γh {gh:.0e}", gamma_harmonic=gh))
    for gh in (3e5, 5e5):
        out.append(_tuned(f"Γ1 0, Γh {gh:.0e}", gamma_theta=(0.0,) + g[1:], gamma_harmonic=gh))
    for k in (3000.0, 4000.0):
        out.append(_tuned(f"k {k:g}", k=k))
    out.append(_tuned("1..7", harmonics=tuple(range(1, 8))))
    out.append(_tuned("1..11", harmonics=tuple(range(1, 12))))
    return out


def tune_rows() -> list[B.Row]:
    """The feedback gain k of the twin-tuned row (and γ4 with it) about the default, on twin 2.1.0."""
    from dataclasses import replace

    g = B.TWIN_HARMONICS.gamma_theta[:3]
    out = [_tuned("bench default")]
    settings = [(f"k {k:g}, γ4 2e6", k, 2e6) for k in (3500.0, 3750.0, 4000.0, 4250.0)]
    settings += [("k 3750, γ4 1.5e6", 3750.0, 1.5e6), ("k 4000, γ4 1e6", 4000.0, 1e6)]
    for name, k, g4 in settings:
        if replace(B.TWIN_HARMONICS, k=k, gamma_theta=g + (g4,)) != B.TWIN_HARMONICS:
            out.append(_tuned(name + (" (twin 2.0.0's default)" if k == 3500.0 else ""), k=k, gamma_theta=g + (g4,)))
    return out


def _rows(which: str) -> list[B.Row]:
    if which == "sweep":
        return sweep_rows()
    if which == "tune":
        return tune_rows()
    rows = [r for r in B.all_rows() if r.case == B.T452 and r.closed_floor]
    if which == "twin":
        rows = [r for r in rows if "twin-tuned" in r.controller]
    return rows


def _opts(seed: int, init: str, periods: float) -> B.BenchOptions:
    return B.BenchOptions(init_rate_v_per_s=0.1 if init == "thesis" else 10.0,
                          hold_s=10.0 if init == "thesis" else 0.5, seed=seed, periods=periods, cost_ticks=10)


def _aperiodic_rms_nm(res: Any, periods: int = 10) -> float:
    n = int(round(PERIOD_S * FS))
    e = (res.y_um - res.yd_um)[-periods * n:].reshape(periods, n)
    return float(np.sqrt(np.mean((e - e.mean(axis=0)) ** 2)) * 1e3)


def one_seed(seed: int, init: str, periods: float, which: str) -> dict[str, Any]:
    """Everything part 3 prints for one seed (plain numbers: it runs in a worker process)."""
    t0 = time.perf_counter()
    opts = _opts(seed, init, periods)
    ctx = B.BenchContext(opts, B.identify_model(opts))
    out: dict[str, Any] = {"seed": seed, "rows": {}}
    partner = None
    try:
        held = ctx.held(FS, 0.0)
        partner = B.partner_bridge(opts, FS, 0.0)      # the same state, another draw of the noise
        y = B.held_record_um(copy.deepcopy(held), FS, 0.0)
        out["open_floor_nm"] = B.noise_floor_nm(copy.deepcopy(held), FS, 0.0)
        out["open_rms_nm"] = float(np.sqrt(np.mean((y.reshape(-1, 200) - y.reshape(-1, 200).mean(axis=1, keepdims=True))
                                                   ** 2)) * 1e3)
        for r in _rows(which):
            rc = ctx.row(r)
            b = copy.deepcopy(held)
            try:
                res = B.track(b, r.make(rc), r.traj, rate_hz=FS, periods=periods, initialise=None, start=None,
                              held_v=r.start_v, bridge_opts=B.BENCH_BRIDGE)
            finally:
                b.close()
            tn = B.tracking_noise(r.make, rc, copy.deepcopy(partner), r.traj, periods, r.anchor_offset_um, res)
            m = res.metrics["measured"]
            fl = B.closed_loop_floor(r.make, rc, copy.deepcopy(held), r.traj, periods)
            out["rows"][r.controller] = {"e_M": m.e_M_nm, "L2": m.L2_nm, "e_F": m.e_F_nm,
                                         "aperiodic_rms": _aperiodic_rms_nm(res), "floor": fl.as_dict(),
                                         "noise_only": tn.as_dict()}
    finally:
        ctx.close()
        if partner is not None:
            partner.close()
    out["wall_s"] = time.perf_counter() - t0
    return out


# --- parts 1 and 2 (seed 1) --------------------------------------------------------------------------
def spectrum(ctx: B.BenchContext) -> None:
    from scipy.signal import welch

    y = B.held_record_um(copy.deepcopy(ctx.held(FS, 0.0)), FS, 0.0, hold_s=10.5, settle_s=0.5)
    k = 201
    n = (y - np.convolve(y, np.ones(k) / k, "same"))[k:-k] * 1e3     # nm, drift removed
    sigma = float(np.std(n))
    f, p = welch(n, fs=FS, nperseg=2048)
    white = 2.0 * sigma ** 2 / FS
    print(f"1. sensor noise, open loop, held at 0 V after the initialisation (10 s at {FS // 1000} kHz, seed 1): "
          f"σ {sigma:.3f} nm; PSD / (2σ²/fs = {white:.3e} nm²/Hz, white):")
    bands = ((10, 100), (100, 500), (500, 1000), (1000, 2000), (2000, 3500), (3500, 4990))
    print("   " + ", ".join(f"{lo}-{hi} Hz {np.mean(p[(f >= lo) & (f < hi)]) / white:.3f}" for lo, hi in bands))
    ac = [float(np.mean(n[:-j] * n[j:]) / np.mean(n * n)) for j in (1, 2, 3, 5, 10)]
    print("   autocorrelation at lags 1, 2, 3, 5, 10 samples: " + ", ".join(f"{a:+.4f}" for a in ac)
          + f" (±{2 / math.sqrt(n.size):.4f} is chance)")


def small_signal_slope(ctx: B.BenchContext) -> float:
    """dy/du (µm/V) for 35 mV at 20 Hz about the hold point, over the twin's |G(20 Hz)| (unit DC)."""
    from arc_loop_margin import twin_dynamics

    from piezo_hil.identification.dynamics import frequency_response

    b = copy.deepcopy(ctx.held(FS, 0.0))
    try:
        fr = frequency_response(b, offsets_v=(0.0,), freqs_hz=(20.0,), rate_hz=FS)
    finally:
        b.close()
    return float(fr.gain_um_per_v[0][0] / abs(twin_dynamics(FS, np.array([20.0]))[0]))


def prediction(ctx: B.BenchContext, row: B.Row) -> list[tuple[str, float]]:
    from arc_loop_margin import twin_dynamics

    from piezo_hil.control.loop import arc_hold_loop, bode_mean_log, noise_gain, step_fit_plant
    from piezo_hil.metrics import window_max_um

    rc = ctx.row(row)
    ctrl = row.make(rc)
    cfg, basis = ctrl.cfg, ctrl.basis
    hs = basis.harmonics if basis is not None else ()
    psi = getattr(basis, "adapt_phase_rad", None)
    x1 = float(np.mean(B.held_record_um(copy.deepcopy(ctx.held(FS, 0.0)), FS, 0.0, hold_s=0.6)))
    n = 1 << 15
    f = np.fft.rfftfreq(n, 1.0 / FS)
    f[0] = 1e-3                         # S(1) = 0 (the integrators); ln|S| there is a single point
    slope_ss = small_signal_slope(ctx)
    print(f"2. linearised loop of '{row.controller}' held at y = {x1:.3f} µm, u = 0 V "
          f"(k {cfg.k:g}, θ̂(0)[:3] {', '.join(f'{t:.4g}' for t in cfg.theta0[:3])}):")
    rng = np.random.default_rng(0)
    got = []
    for pname in ("twin's exact G(z)", "identified step fit"):
        for sname, slope in (("k_u", rc.ku), ("small-signal", slope_ss)):
            p = slope * twin_dynamics(FS, f) if pname.startswith("twin") else step_fit_plant(f, rc.step_fit, slope, FS)
            S = 1.0 / (1.0 + arc_hold_loop(f, cfg, p, FS, hs, 100.0, psi, x1_um=x1, x2_v=0.0))
            st, sw = [], []
            for _ in range(16):
                w = rng.standard_normal(n)
                st.append(np.mean(window_max_um(np.fft.irfft(np.fft.rfft(w) * S, n), FS, 2 * PERIOD_S, False)))
                sw.append(np.mean(window_max_um(w, FS, 2 * PERIOD_S, True)))
            i = int(np.argmax(np.abs(S)))
            ratio = float(np.mean(st) / np.mean(sw))
            got.append((f"{pname}, {sname} slope {slope:.3f}", ratio))
            print(f"   {pname:20s} at the {sname:12s} slope {slope:.3f} µm/V: √mean|S|² {noise_gain(S):.3f}, "
                  f"mean ln|S| {bode_mean_log(S):+.4f}, peak |S| {abs(S[i]):.2f} at {f[i]:.0f} Hz, "
                  f"e_F statistic of S·n / of n {ratio:.3f}")
    return got


def _stats(v: list[float]) -> str:
    return f"{np.mean(v):5.2f} ({np.min(v):5.2f}-{np.max(v):5.2f})"


def _seeds(s: str) -> list[int]:
    out: list[int] = []
    for part in s.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        elif part.strip():
            out.append(int(part))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--seeds", default="1-8", help="e.g. 1-8 or 1,3,5")
    ap.add_argument("--init", choices=("thesis", "quick"), default="thesis")
    ap.add_argument("--periods", type=float, default=20.0)
    ap.add_argument("--rows", choices=("twin", "all", "sweep", "tune"), default="twin",
                    help="twin: the twin-tuned harmonic row; all: every §4.5.2 sine ARC row with a closed-loop floor; "
                         "sweep: variants of the twin-tuned row's settings (sweep_rows); tune: its k (tune_rows)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes for part 3")
    ap.add_argument("--no-model", action="store_true", help="skip parts 1 and 2")
    a = ap.parse_args(argv)
    seeds = _seeds(a.seeds)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        futs = [pool.submit(one_seed, s, a.init, a.periods, a.rows) for s in seeds]
        if not a.no_model:
            opts = _opts(1, a.init, a.periods)
            ctx = B.BenchContext(opts, B.identify_model(opts))
            try:
                spectrum(ctx)
                pred = prediction(ctx, _rows("twin")[0])
            finally:
                ctx.close()
        runs = [fu.result() for fu in futs]
    print(f"3. over seeds {a.seeds} ({a.init} initialisation, {a.periods:g} periods; nm, mean (min-max))")
    opn = [r["open_floor_nm"] for r in runs]
    sig = [r["open_rms_nm"] for r in runs]
    print(f"   open-loop floor {_stats(opn)}; open-loop noise RMS σ {_stats(sig)}")
    if not a.no_model:
        lo, hi = min(p[1] for p in pred), max(p[1] for p in pred)
        print(f"   predicted closed-loop floor (open-loop floor × the ratios of part 2, {lo:.3f}-{hi:.3f}): "
              f"{np.mean(opn) * lo:.2f}-{np.mean(opn) * hi:.2f}")
    for name in runs[0]["rows"]:
        rows = [r["rows"][name] for r in runs]
        ef = [x["e_F"] for x in rows]
        fl_ef = [x["floor"]["e_F_nm"] for x in rows]
        fl_w = [x["floor"]["window_mean_nm"] for x in rows]
        print(f"   {name}")
        print(f"     row:   e_M {_stats([x['e_M'] for x in rows])}  L2 {_stats([x['L2'] for x in rows])}  "
              f"e_F {_stats(ef)}  aperiodic RMS {_stats([x['aperiodic_rms'] for x in rows])}")
        print(f"     hold:  e_F {_stats(fl_ef)}  mean over windows {_stats(fl_w)}  RMS {_stats([x['floor']['rms_nm'] for x in rows])}")
        no_w = [x["noise_only"]["window_mean_nm"] for x in rows]
        print(f"     tracking, noise only ((e_a - e_b)/√2 of two draws of the noise, last 10 periods): e_F "
              f"{_stats([x['noise_only']['e_F_nm'] for x in rows])}  mean over windows {_stats(no_w)}  "
              f"RMS {_stats([x['noise_only']['rms_nm'] for x in rows])}")
        print(f"     row e_F / tracking noise-only window mean {np.mean(ef) / np.mean(no_w):.3f}")
        print(f"     row e_F / open-loop floor {np.mean(ef) / np.mean(opn):.3f}; / hold e_F {np.mean(ef) / np.mean(fl_ef):.3f}; "
              f"/ hold mean over windows {np.mean(ef) / np.mean(fl_w):.3f}; hold window mean / open-loop floor "
              f"{np.mean(fl_w) / np.mean(opn):.3f}; seeds with row e_F ≤ 4.6: {sum(e <= 4.6 for e in ef)}/{len(ef)}; "
              f"with L2 ≤ 6.54: {sum(x['L2'] <= 6.54 for x in rows)}/{len(rows)}")
        print("     per seed (e_F row / hold e_F / hold windows / open floor): "
              + "; ".join(f"{r['seed']}: {x['e_F']:.2f}/{x['floor']['e_F_nm']:.2f}/{x['floor']['window_mean_nm']:.2f}/"
                          f"{r['open_floor_nm']:.2f}" for r, x in zip(runs, rows)))
    print(f"whole study: {time.perf_counter() - t0:.0f} s wall ({a.jobs} processes; a shared machine: noisy)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
