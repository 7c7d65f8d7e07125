#!/usr/bin/env python3
"""The sweeps behind the benchmark's pseudo-triangle, 9 µm, 10 µm and Table 3.3 rows, on the twin.

    PYTHONPATH=. python scripts/harmonics_study.py                       # every part, seed 1
    PYTHONPATH=. python scripts/harmonics_study.py --part tri --seed 2   # one part, another seed

Each part is a list of benchmark rows (``piezo_hil.bench`` factories, the same code the benchmark
runs) run with ``run_bench``: one identification, every row from its own copy of the initialised
twin (thesis initialisation by default), 20 periods. Printed per row: e_M / L2 / e_F on the
measured position (nm); for the periodic rows also the error of the last 10 periods split into
its periodic part (the mean period: what a richer basis or model could still remove) and the
rest (noise and what the loop adds), and the amplitudes of the periodic part's first harmonics
(nm). Table 3.3 rows: max error in % of the range and sqrt(MSE) in nm beside the thesis's.

Parts: tri (50 Hz pseudo-triangle, §4.5.2), d9 (9 µm 100 Hz sine, §4.6.2), t33 (Table 3.3),
s10 (10 µm 100 Hz sine, §3.5.1), d9span (the best any displacement- or time-harmonic amplitudes
could do on the 9 µm sine: a least-squares bound through the linearised loop).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from piezo_hil import bench as B
from piezo_hil.trajectories import PseudoTriangle, Sine, table_3_2

TRI = PseudoTriangle(2.4, 50.0)
S9 = Sine(9.0, 100.0)
S10 = Sine(10.0, 100.0)
G_TRI = (4.0, 4e5, 4e5, 5e5)       # Γ1..Γ4 of the twin-tuned triangle row


def tri_rows() -> list[B.Row]:
    def row(name: str, make: object, dyn: bool = False) -> B.Row:
        return B.Row("tri", name, make, TRI, 10_000, needs_dynamics=dyn)  # type: ignore[arg-type]

    odd = {n: tuple(range(1, n + 1, 2)) for n in (5, 7, 11, 13, 15, 19, 23, 29)}
    rows = [row("ARC, ch. 3 settings", B.arc_thesis),
            row("1,3,5, thesis's settings", B.arc_time(50.0))]
    # adapted on the plain basis (the thesis's eq. 3.15)
    for name, hs in (("odd to 5", odd[5]), ("odd to 7", odd[7]), ("odd to 11", odd[11]), ("odd to 13", odd[13]),
                     ("1..9", tuple(range(1, 10)))):
        for k in (5000.0, 6000.0, 8000.0):
            rows.append(row(f"plain, {name}, k {k:g}, Γ (4, 4e5, 4e5, 5e5 | 1e5), θ̂(0) id",
                            B.arc_time_plain(50.0, hs, k, G_TRI, 1e5, identified=True)))
    rows.append(row("plain, odd to 11, k 6000, Γ (4, 4e5, 4e5, 5e5 | 1e5), thesis's θ̂(0)",
                    B.arc_time_plain(50.0, odd[11], 6000.0, G_TRI, 1e5)))
    # each pair adapted on its basis turned by ψ_n (HarmonicTuning, arc_time_twin)
    for name, hs in (("odd to 11", odd[11]), ("odd to 15", odd[15]), ("odd to 19", odd[19]), ("odd to 23", odd[23]),
                     ("odd to 29", odd[29]), ("1..9", tuple(range(1, 10))), ("1..15", tuple(range(1, 16)))):
        for k in (3500.0, 5000.0):
            for g4 in (5e5, 2e6):
                rows.append(row(f"ψ_n, {name}, k {k:g}, Γ4 {g4:g}, Γh 1e5",
                                B.arc_time_twin(50.0, B.HarmonicTuning(harmonics=hs, k=k, gamma_harmonic=1e5,
                                                                       gamma_theta=(4.0, 4e5, 4e5, g4)))))
    rows.append(row("ψ_n, odd to 19, k 3500, Γ4 2e6, Γh 3e5",
                    B.arc_time_twin(50.0, B.HarmonicTuning(harmonics=odd[19], k=3500.0, gamma_harmonic=3e5))))
    rows.append(row("Dahl FF at g_d, no harmonics", B.arc_dahl(TRI.span_um, dynamics=True), True))
    for hs in ((1, 3, 5), (1, 2, 3, 4, 5), (1, 3, 5, 7), tuple(range(1, 8))):
        for k in (6000.0, 8000.0):
            rows.append(row(f"Dahl FF at g_d + {hs}, k {k:g}", B.arc_time_dahl(50.0, TRI.span_um, hs, k), True))
    return rows


def d9_rows() -> list[B.Row]:
    def row(name: str, make: object, dyn: bool = False) -> B.Row:
        return B.Row("d9", name, make, S9, 10_000, start_v=-2.0, anchor_offset_um=1.5, needs_dynamics=dyn)  # type: ignore[arg-type]

    rows = [row("ARC, ch. 3 settings, Γ scaled", B.arc_span(9.0)),
            row("displacement 1, thesis's settings", B.arc_disp(9.0))]
    for hs in ((1,), (1, 2), (1, 2, 3)):
        for k in (5000.0, 6000.0, 7000.0, 8000.0):
            rows.append(row(f"displacement {hs}, k {k:g}", B.arc_disp_twin(9.0, hs, k)))
    for k in (6000.0, 7000.0, 8000.0):
        rows.append(row(f"displacement (1,), k {k:g}, θ̂(0) id", B.arc_disp_twin(9.0, (1,), k, identified=True)))
    for hs in ((1, 2, 3, 4, 5), tuple(range(1, 8))):
        for k in (4000.0, 5000.0, 6000.0):
            for gh in (1e5, 2e5):
                rows.append(row(f"time plain {hs}, k {k:g}, Γh {gh:g}", B.arc_time_plain(100.0, hs, k, B._G9, gh)))
    for hs in ((1, 2, 3, 4, 5), tuple(range(1, 8)), tuple(range(1, 10))):
        for k in (3000.0, 3500.0, 4000.0, 5000.0):
            for gh in (2e5, 3e5):
                rows.append(row(f"time ψ_n {hs}, k {k:g}, Γh {gh:g}, θ̂(0) id",
                                B.arc_time_twin(100.0, B.HarmonicTuning(harmonics=hs, k=k, gamma_theta=B._G9,
                                                                        gamma_harmonic=gh))))
    rows.append(row("Dahl FF at g_d (S10's settings)", B.arc_dahl(9.0, dynamics=True), True))
    rows.append(row("Dahl FF at g_d, identified θ̂(0), k 6000", B.arc_dahl_identified(9.0), True))
    return rows


def t33_rows() -> list[B.Row]:
    rows = []
    for prof in "abcdef":
        traj = table_3_2(prof)
        span = 6.0 if prof in "ace" else 8.0
        bj, th = B.TABLE_3_3[prof]
        for name, make, dyn in (("FF at y_d (thesis's θ̂(0))", B.arc_dahl(span), False),
                                ("FF at g_d", B.arc_dahl(span, dynamics=True), True),
                                ("FF at g_d, θ̂(0) id, k 7000", B.arc_dahl_identified(span, 7000.0), True),
                                ("FF at g_d, θ̂(0) id, k 6000", B.arc_dahl_identified(span, 6000.0), True)):
            rows.append(B.Row(f"({prof})", name, make, traj, 50_000, start_v=-2.0, anchor_offset_um=1.5,
                              table33=(bj, th), periods=B.TABLE_3_3_PERIODS[prof], needs_dynamics=dyn))
    return rows


def s10_rows() -> list[B.Row]:
    def row(name: str, make: object, dyn: bool) -> B.Row:
        return B.Row("s10", name, make, S10, 50_000, start_v=-2.0, anchor_offset_um=1.5, needs_dynamics=dyn)  # type: ignore[arg-type]

    return [row("Dahl FF at y_d", B.arc_dahl(10.0), False),
            row("Dahl FF at g_d (bench)", B.arc_dahl(10.0, dynamics=True), True),
            row("Dahl FF at g_d, θ̂(0) id, k 7000", B.arc_dahl_identified(10.0, 7000.0), True),
            row("Dahl FF at g_d, θ̂(0) id, k 6000", B.arc_dahl_identified(10.0, 6000.0), True)]


def _frozen_disp(k: float) -> object:
    """§4.6's row with the displacement amplitudes frozen at 0 (Γ = 0): the error it leaves is what
    a basis would have to cancel."""
    def make(c: B.RowContext) -> object:
        ctrl = B.arc_disp_twin(9.0, (1,), k)(c)
        return type(ctrl)(ctrl.cfg.with_(gamma=ctrl.cfg.gamma[:4] + (0.0, 0.0)), ctrl.basis)
    return make


def d9span_rows() -> list[B.Row]:
    return [B.Row("d9span", f"no basis (amplitudes frozen), k {k:g}", _frozen_disp(k), S9, 10_000, start_v=-2.0,
                  anchor_offset_um=1.5, needs_dynamics=True) for k in (7000.0, 8000.0)]


def span_bound(rr: B.RowResult, ctx: B.BenchContext) -> str:
    """The best any amplitudes of a basis could do: the mean period's error e0, the basis functions
    passed through the linearised path from v to e (step fit × k_u, the ARC's integrator and
    feedback, as ``harmonic_adapt_phases``), least squares. Displacement harmonics 1..3 against
    time harmonics 1..5."""
    res, r = rr.extra["result"], rr.row
    n, dt = int(round(r.traj.period_s * r.rate_hz)), 1.0 / r.rate_hz
    e0 = ((res.y_um - res.yd_um) * 1e3)[-10 * n:].reshape(10, n).mean(axis=0)
    fit, ku = ctx.step_fit(), ctx.ku(r.rate_hz, r.start_v, 9.0)
    ctrl = r.make(ctx.row(r))
    cfg = ctrl.cfg
    a, t1, t2, td = fit.fast_fraction, fit.tau1_s, fit.tau2_s, fit.delay_s

    def path(w: float) -> complex:
        s, z = 1j * w, complex(math.cos(w * dt), math.sin(w * dt))
        p = ku * complex(math.cos(-w * td), math.sin(-w * td)) * (a / (1 + s * t1) + (1 - a) / (1 + s * t2))
        integ = dt / (z - 1.0 + cfg.theta0[2] * dt)
        c = cfg.k - cfg.theta0[1] + cfg.gamma[3] * dt / (z - 1.0)
        return p * integ / (1.0 + p * integ * c)

    f = np.fft.rfftfreq(n, dt)
    hf = np.array([path(2 * math.pi * max(x, 1e-3)) for x in f])
    yd_dot = np.gradient(res.yd_um, dt)[-n:]
    s_um = np.cumsum(np.abs(yd_dot)) * dt
    t = np.arange(n) * dt
    out = []
    for name, basis in (("displacement 1", [np.cos(s_um * 2 * math.pi / 18.0), np.sin(s_um * 2 * math.pi / 18.0)]),
                        ("displacement 1..3", [g(m * s_um * 2 * math.pi / 18.0) for m in (1, 2, 3) for g in (np.cos, np.sin)]),
                        ("time 1..5", [g(2 * math.pi * 100.0 * m * t) for m in range(1, 6) for g in (np.cos, np.sin)])):
        cols = [np.fft.irfft(np.fft.rfft(b) * hf, n) * 1e3 for b in [np.ones(n)] + basis]
        th = np.linalg.lstsq(np.array(cols).T, e0, rcond=None)[0]
        left = e0 - np.array(cols).T @ th
        out.append(f"{name}: max {np.abs(left).max():.0f} rms {left.std():.0f}")
    return f"e0 max {np.abs(e0).max():.0f} nm; best amplitudes leave " + ", ".join(out)


PARTS = {"tri": tri_rows, "d9": d9_rows, "t33": t33_rows, "s10": s10_rows, "d9span": d9span_rows}


def decompose(res: object, period_s: float, rate_hz: int, n_periods: int = 10, n_harm: int = 12) -> str:
    """The last ``n_periods``' error: max of its mean period, rms of the rest, harmonics of the mean (nm)."""
    e = (res.y_um - res.yd_um) * 1e3  # type: ignore[attr-defined]
    n = int(round(period_s * rate_hz))
    last = e[-n_periods * n:].reshape(n_periods, n)
    mean = last.mean(axis=0)
    rest = last - mean
    t = np.arange(n) / rate_hz
    amp = [abs(2.0 * np.mean(mean * np.exp(-2j * math.pi * h * t / period_s))) for h in range(1, n_harm + 1)]
    return (f"periodic max {np.abs(mean).max():5.1f}, rest rms {rest.std():4.1f} | harmonics "
            + " ".join(f"{a:.0f}" for a in amp))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--part", default="tri,d9,t33,s10", help="comma-separated: " + ", ".join(PARTS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--init", choices=("thesis", "quick"), default="thesis")
    a = ap.parse_args(argv)
    opts = B.BenchOptions(init_rate_v_per_s=0.1 if a.init == "thesis" else 10.0,
                          hold_s=10.0 if a.init == "thesis" else 0.5, seed=a.seed, cost_ticks=10,
                          keep_results=True)
    for part in (p.strip() for p in a.part.split(",") if p.strip()):
        if part not in PARTS:
            ap.error(f"unknown part {part!r}; choose from {', '.join(PARTS)}")
        run = B.run_bench(opts, rows=PARTS[part](),
                          progress=lambda name, i, n: print(f"  [{i}/{n - 1}] {name}", file=sys.stderr, flush=True))
        print(f"== {part}, seed {a.seed}, {a.init} initialisation ==")
        for rr in run.results:
            r, m = rr.row, rr.measured
            if rr.error or m is None:
                print(f"{r.case} {r.controller:58s} failed: {rr.error}")
                continue
            if r.table33:
                th = r.table33[1].split(" / ")
                print(f"{r.case} {r.controller:30s} max % {m.max_error_pct:5.2f} (thesis {th[0]}), sqrt(MSE) "
                      f"{1e3 * math.sqrt(m.mse_um2):6.2f} nm (thesis {1e3 * math.sqrt(float(th[1])):5.2f}), "
                      f"e_F {m.e_F_nm:5.1f}")
                continue
            line = f"{r.controller:58s} {m.e_M_nm:6.1f} / {m.L2_nm:6.2f} / {m.e_F_nm:6.2f}"
            res = rr.extra.get("result")
            if res is not None and r.traj.period_s:
                line += " | " + decompose(res, r.traj.period_s, r.rate_hz)
            if part == "d9span" and run.context is not None:
                line += "\n    " + span_bound(rr, run.context)
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
