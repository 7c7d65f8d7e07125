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
could do on the 9 µm sine, with θ̂1..θ̂3 as adapted and with them free: least-squares and minimax
bounds through the linearised loop, ω_s at period 2L and L), d9fix (displacement harmonic 1 with
θ̂1..θ̂3 held where d9span's θ-free fit puts them), d9k (the 9 µm displacement rows against k and Γ_h:
which ring, which settle, on twin 2.1.0), idb (bounds from ranges about the identified
values against the thesis's, on the Table 3.1, §4.5.2 and 9 µm rows), d9dahl (the 9 µm rows and
bounds on a plant that is the thesis's Dahl model with its step dynamics, and the twin's 9 µm minor
loop beside the model's).
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
from dataclasses import dataclass

import numpy as np

from piezo_hil import bench as B
from piezo_hil.control.arc import ARC, ARCConfig
from piezo_hil.hal import BridgeConfig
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


def _with_identified_bounds(make: object) -> object:
    """A row's ARC with θ1..θ4's bounds from ranges about the identified values (``B.identified_bounds``)."""
    def m(c: B.RowContext) -> object:
        ctrl = make(c)                                               # type: ignore[operator]
        return ARC(B.identified_bounds(c, ctrl.cfg), ctrl.basis)
    return m


def idb_rows() -> list[B.Row]:
    """Identified bounds against the thesis's on the Table 3.1, §4.5.2 and 9 µm rows (defaults unchanged)."""
    s24 = Sine(2.4, 100.0)
    rows = []
    for name, make, rate in (("T31 ARC, thesis's settings", B.arc_thesis, 50_000),
                             ("T31 ARC, identified θ̂(0)", B.arc_identified, 50_000),
                             ("T452 time 1,3,5, identified θ̂(0), k, Γ × θ̂1/1.6", B.arc_time_scaled(100.0), 10_000),
                             ("T452 time 1..9, twin-tuned, ψ_n", B.arc_time_twin(100.0), 10_000)):
        for tag, mk in (("thesis's bounds", make), ("identified bounds", _with_identified_bounds(make))):
            rows.append(B.Row("idb", f"{name}, {tag}", mk, s24, rate, needs_dynamics=True))  # type: ignore[arg-type]

    def d9(name: str, make: object) -> B.Row:
        return B.Row("idb", name, make, S9, 10_000, start_v=-2.0, anchor_offset_um=1.5, needs_dynamics=True)  # type: ignore[arg-type]

    rows.append(d9("D9 displacement 1, thesis's settings, identified bounds", _with_identified_bounds(B.arc_disp(9.0))))
    for hs in ((1,), (1, 2, 3)):
        for k in (5000.0, 6000.0, 7000.0):
            rows.append(d9(f"D9 displacement {hs}, k {k:g}, thesis's θ̂(0) and bounds", B.arc_disp_twin(9.0, hs, k)))
            rows.append(d9(f"D9 displacement {hs}, k {k:g}, identified θ̂(0) and bounds", B.arc_disp_identified(9.0, hs, k)))
    return rows


def _frozen_disp(k: float) -> object:
    """§4.6's row with the displacement amplitudes frozen at 0 (Γ = 0): the error it leaves is what
    a basis would have to cancel."""
    def make(c: B.RowContext) -> object:
        ctrl = B.arc_disp_twin(9.0, (1,), k)(c)
        return type(ctrl)(ctrl.cfg.with_(gamma=ctrl.cfg.gamma[:4] + (0.0, 0.0)), ctrl.basis)
    return make


def _theta_held(k: float, theta: tuple[float, float, float], amplitude_bound: float = 500.0) -> object:
    """Displacement harmonic 1 with θ̂1..θ̂3 held (Γ1..3 = 0) at ``theta``: where ``d9span``'s
    θ-free least squares put them; θ2's lower bound opened to take them."""
    def make(c: B.RowContext) -> object:
        ctrl = B.arc_disp_twin(9.0, (1,), k)(c)
        cfg = B._amplitudes_within(ctrl.cfg, amplitude_bound)
        cfg = cfg.with_(theta_min=(0.5, -500.0, 100.0) + cfg.theta_min[3:], theta0=tuple(theta) + cfg.theta0[3:],
                        gamma=(0.0, 0.0, 0.0) + cfg.gamma[3:])
        return type(ctrl)(cfg, ctrl.basis)
    return make


def d9fix_rows() -> list[B.Row]:
    return [B.Row("d9fix", f"displacement 1, k 7000, θ̂1..3 held at {th}", _theta_held(7000.0, th), S9, 10_000,
                  start_v=-2.0, anchor_offset_um=1.5)
            for th in ((1.123, 211.0, 513.0), (1.111, 185.0, 494.0), (1.0, 250.0, 560.0))] + \
        [B.Row("d9fix", f"displacement 1, k 7000, θ̂1..3 held at {th}, amplitudes ±1500",
               _theta_held(7000.0, th, 1500.0), S9, 10_000, start_v=-2.0, anchor_offset_um=1.5)
         for th in ((1.123, 211.0, 513.0), (1.111, 185.0, 494.0))]


def d9span_rows() -> list[B.Row]:
    def row(name: str, make: object) -> B.Row:
        return B.Row("d9span", name, make, S9, 10_000, start_v=-2.0, anchor_offset_um=1.5, needs_dynamics=True)  # type: ignore[arg-type]

    return ([row(f"no basis (amplitudes frozen), k {k:g}", _frozen_disp(k)) for k in (7000.0, 8000.0)]
            + [row("displacement 1, thesis's settings", B.arc_disp(9.0)),
               row("displacement (1,), k 7000", B.arc_disp_twin(9.0, (1,), 7000.0))])


def _mean_period(x: np.ndarray, n: int, periods: int = 10) -> np.ndarray:
    return x[-periods * n:].reshape(periods, n).mean(axis=0)


def _minimax(cols: np.ndarray, e0: np.ndarray) -> float:
    """min over c of max |e0 - cols c| (a linear programme): the bound on e_F's periodic part."""
    from scipy.optimize import linprog

    n, m = cols.shape
    # variables (c, t): minimise t subject to ±(e0 - cols c) <= t
    a_ub = np.block([[-cols, -np.ones((n, 1))], [cols, -np.ones((n, 1))]])
    b_ub = np.concatenate([-e0, e0])
    sol = linprog(np.r_[np.zeros(m), 1.0], A_ub=a_ub, b_ub=b_ub, bounds=[(None, None)] * m + [(0, None)])
    return float(sol.x[-1]) if sol.success else math.nan


@dataclass(frozen=True)
class Run:
    """One tracking run's records (µm, V) and what the linearised path needs: the step's terms and k_u."""

    y_um: np.ndarray
    yd_um: np.ndarray
    u_v: np.ndarray
    theta: np.ndarray
    period_s: float
    rate_hz: int
    cfg: ARCConfig
    fit: object                       # fast_fraction, tau1_s, tau2_s, delay_s (a StepFit)
    ku_um_per_v: float

    @classmethod
    def of_row(cls, rr: B.RowResult, ctx: B.BenchContext) -> Run:
        res, r = rr.extra["result"], rr.row
        return cls(res.y_um, res.yd_um, res.u_v, res.theta, r.traj.period_s, r.rate_hz, r.make(ctx.row(r)).cfg,
                   ctx.step_fit(), ctx.ku(r.rate_hz, r.start_v, 9.0))


def basis_bounds(run: Run, theta_free: bool = False) -> list[tuple[str, float, float, np.ndarray]]:
    """The best any amplitudes of a basis could do on a run: the mean period's error e0, the basis
    functions (and a constant, θ4) passed through the linearised path from v to e (step fit × k_u,
    the ARC's integrator and feedback at θ̂(0), as ``harmonic_adapt_phases``), fitted by least
    squares (what a gradient law's equilibrium is near: the path's phase is within ±26° from 100 to
    700 Hz) and by minimax (max |e|, the periodic part of e_F: no adaptation law aims at it). With
    ``theta_free`` the regressor columns of θ1..θ3 (eq. 3.11: -ẏ_d, -x1, x2 over the mean period)
    are fitted too: a change δθ̂ enters v as -φᵀδθ̂, through the same path (to first order: the
    path's θ̂2, θ̂3 and the run's u are kept). Bases: displacement harmonics of period 2L (ours: one
    trajectory period, s advances 2L) and L (the span), displacement 1 with its copy weighted by
    |ẏ_d| (ḋ_g = d_g'(s) ṡ in eq. 4.4), and time harmonics 1..5. Returns (name, max left by the
    least-squares fit, by the minimax fit, the least-squares coefficients; θ1..3's last)."""
    n, dt = int(round(run.period_s * run.rate_hz)), 1.0 / run.rate_hz
    e0 = _mean_period((run.y_um - run.yd_um) * 1e3, n)
    fit, ku, cfg = run.fit, run.ku_um_per_v, run.cfg
    a, t1, t2, td = (float(getattr(fit, x)) for x in ("fast_fraction", "tau1_s", "tau2_s", "delay_s"))

    def path(w: float) -> complex:
        s, z = 1j * w, complex(math.cos(w * dt), math.sin(w * dt))
        p = ku * complex(math.cos(-w * td), math.sin(-w * td)) * (a / (1 + s * t1) + (1 - a) / (1 + s * t2))
        integ = dt / (z - 1.0 + cfg.theta0[2] * dt)
        c = cfg.k - cfg.theta0[1] + cfg.gamma[3] * dt / (z - 1.0)
        return p * integ / (1.0 + p * integ * c)

    f = np.fft.rfftfreq(n, dt)
    hf = np.array([path(2 * math.pi * max(x, 1e-3)) for x in f])
    yd_dot = _mean_period(np.gradient(run.yd_um, dt), n)
    s_um = np.cumsum(np.abs(yd_dot)) * dt              # s(t) = ∫|ẏ_d| dt over the period (eq. 4.25)
    t = np.arange(n) * dt
    span = float(np.ptp(_mean_period(run.yd_um, n)))
    theta_cols = [-yd_dot, -_mean_period(run.y_um, n), _mean_period(run.u_v, n)] if theta_free else []
    w_dot = np.abs(yd_dot) / np.abs(yd_dot).max()

    def disp(period: float, hs: tuple[int, ...]) -> list[np.ndarray]:
        return [g(m * s_um * 2 * math.pi / period) for m in hs for g in (np.cos, np.sin)]

    out = []
    for name, basis in (("none", []),
                        ("displacement 1, period 2L", disp(2 * span, (1,))),
                        ("displacement 1..3, period 2L", disp(2 * span, (1, 2, 3))),
                        ("displacement 1, period L", disp(span, (1,))),
                        ("displacement 1..3, period L", disp(span, (1, 2, 3))),
                        ("displacement 1 and |ẏd|·it, 2L", disp(2 * span, (1,)) + [w_dot * b for b in disp(2 * span, (1,))]),
                        ("time 1..5", [g(2 * math.pi * m * t / run.period_s) for m in range(1, 6)
                                       for g in (np.cos, np.sin)])):
        cols = np.array([np.fft.irfft(np.fft.rfft(b) * hf, n) * 1e3 for b in [np.ones(n)] + basis + theta_cols]).T
        c = np.linalg.lstsq(cols, e0, rcond=None)[0]
        out.append((name, float(np.abs(e0 - cols @ c).max()), _minimax(cols, e0), c))
    return out


def span_bound(run: Run) -> str:
    """:func:`basis_bounds` with the amplitudes only and with θ1..θ3 free, as printed lines."""
    n = int(round(run.period_s * run.rate_hz))
    e0 = _mean_period((run.y_um - run.yd_um) * 1e3, n)
    th = run.theta[-10 * n:].mean(axis=0)[:3]
    lines = [f"e0 max {np.abs(e0).max():.0f} nm, θ̂1..3 over the last periods {th[0]:.3f} {th[1]:.0f} {th[2]:.0f}; "
             "the best amplitudes leave max (least squares / minimax) nm:"]
    fixed, free = basis_bounds(run), basis_bounds(run, theta_free=True)
    for (name, ls0, mm0, _), (_, ls1, mm1, c) in zip(fixed, free):
        lines.append(f"{name:32s} θ̂ fixed {ls0:5.1f} / {mm0:5.1f} | θ1..3 free {ls1:5.1f} / {mm1:5.1f} "
                     f"(least squares at θ̂1..3 {th[0] + c[-3]:.3f} {th[1] + c[-2]:.0f} {th[2] + c[-1]:.0f})")
    return "\n    ".join(lines)


# --- d9dahl: the same rows on a plant that is the thesis's Dahl model (bench-facts' k, σ, h1..h4) ------
@dataclass(frozen=True)
class DahlStep:
    """The thesis's step (§3.2.2): 0.82/(1.52e-4 s + 1) + 0.18/(2.36e-3 s + 1), one 10 kHz sample of delay."""

    fast_fraction: float = 0.82
    tau1_s: float = 1.52e-4
    tau2_s: float = 2.36e-3
    delay_s: float = 1e-4


def dahl_params(curvature: bool = True) -> object:
    """bench-facts' Dahl model (origin -2 V, -3 µm); without ``curvature`` h2..h4 = 0 (a symmetric loop)."""
    from piezo_hil.models.dahl import THESIS_PARAMS, DahlParams
    h = THESIS_PARAMS.h if curvature else (THESIS_PARAMS.h[0], 0.0, 0.0, 0.0)
    return DahlParams(k=THESIS_PARAMS.k, sigma=THESIS_PARAMS.sigma, h=h, u0=-2.0, y0=-3.0)


class DahlStage:
    """u (V) → the extended Dahl model as the plant's hysteresis g(u) (µm, solved sample by sample,
    ``simulate_dahl_plant``) → the step's two first-order terms (exact for g held over a tick) →
    one sample of measurement delay → Gaussian sensor noise. Starts as after the full-loop
    initialisation, at rest at u = -2 V (y = -3 µm)."""

    def __init__(self, noise_um: float = 0.0012, seed: int = 1, dyn: DahlStep = DahlStep(),
                 curvature: bool = True) -> None:
        from piezo_hil.models.dahl import DahlModel
        self.p = dahl_params(curvature)
        self.model = DahlModel(self.p)
        self.model.reset_initialised()
        self.dyn = dyn
        self.rng = np.random.default_rng(seed)
        self.noise = noise_um
        g0 = self.model.y_um
        self.x = [dyn.fast_fraction * g0, (1.0 - dyn.fast_fraction) * g0]
        self.y_prev = g0

    def apply(self, u_v: float, dt: float) -> float:
        """Apply u for one tick; return the measurement taken at the end of it (one sample late)."""
        from piezo_hil.identification.hysteresis import simulate_dahl_plant
        g = float(simulate_dahl_plant(self.p, [u_v], self.model)[0])
        d = self.dyn
        for i, (frac, tau) in enumerate(((d.fast_fraction, d.tau1_s), (1.0 - d.fast_fraction, d.tau2_s))):
            a = math.exp(-dt / tau)
            self.x[i] = a * self.x[i] + (1.0 - a) * frac * g
        meas, self.y_prev = self.y_prev, self.x[0] + self.x[1]
        return meas + self.rng.normal(0.0, self.noise)


def dahl_track(ctrl: object, traj: object, rate_hz: int = 10_000, periods: float = 20.0,
               anchor_offset_um: float = 1.5, seed: int = 1,
               curvature: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The benchmark's tracking loop (trajectory filter of eq. 3.24 from the stage's position) on a
    :class:`DahlStage`. Returns y, y_d (µm), u (V) and θ̂ per tick."""
    from piezo_hil.control.trajectory_filter import TrajectoryFilter

    plant, dt = DahlStage(seed=seed, curvature=curvature), 1.0 / rate_hz
    n = int(round(periods * traj.period_s * rate_hz))             # type: ignore[attr-defined]
    t = np.arange(n) * dt
    yr, yrd, yrdd = traj.evaluate(t)                                # type: ignore[attr-defined]
    y0 = plant.y_prev
    yr = yr + y0 + anchor_offset_um
    u = -2.0
    ctrl.reset(y0, u)                                               # type: ignore[attr-defined]
    filt = TrajectoryFilter()
    filt.reset(y0, 0.0, float(yr[0]), float(yrd[0]))
    y, ys, yds, us, ths = y0, [], [], [], []
    for k in range(n):
        r = filt.step(float(yr[k]), float(yrd[k]), float(yrdd[k]), dt)
        u = ctrl.step(y, r, dt)                                     # type: ignore[attr-defined]
        ys.append(y)
        yds.append(r[0])
        us.append(u)
        ths.append(ctrl.theta)                                      # type: ignore[attr-defined]
        y = plant.apply(u, dt)
    return np.array(ys), np.array(yds), np.array(us), np.array(ths)


def loop_branches(u: np.ndarray, y: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, float]:
    """A quasi-static loop's width: (u_ascending(y) - u_descending(y)) at the fractions ``grid`` of its
    span, in V, and its chord slope (µm/V)."""
    top = int(np.argmax(u))
    ya, ua, yd_, ud = y[:top + 1], u[:top + 1], y[top:][::-1], u[top:][::-1]
    lo, hi = float(y.min()), float(y.max())
    yy = lo + grid * (hi - lo)
    wa = np.interp(yy, np.maximum.accumulate(ya), ua)
    wd = np.interp(yy, np.maximum.accumulate(yd_), ud)
    return wa - wd, (hi - lo) / float(np.ptp(u))


def _quasi_static_cycle(stream: object, a_v: float, rate_hz: int = 10_000, freq_hz: float = 1.0,
                        cycles: int = 3) -> tuple[np.ndarray, np.ndarray]:
    n = int(round(rate_hz / freq_hz))
    tt = np.arange(cycles * n + 1) / rate_hz
    u = -2.0 + a_v * 0.5 * (1.0 - np.cos(2 * math.pi * freq_hz * tt))
    y = stream(u)                                                    # type: ignore[operator]
    return u[-n - 1:], y[-n - 1:]


def d9dahl(opts: B.BenchOptions) -> str:
    """The 9 µm displacement rows and their bounds on the Dahl plant, and the 9 µm minor loop of
    the twin beside the Dahl model's (quasi-static, 1 Hz, from -2 V after the initialisation)."""
    from piezo_hil.identification.hysteresis import simulate_dahl_plant
    from piezo_hil.models.dahl import DahlModel

    out = []
    # the Dahl model's 9 µm loop and its k_u (with and without h2..h4)
    grid = np.linspace(0.1, 0.9, 9)
    ku_d: dict[bool, float] = {}
    width_d: dict[bool, np.ndarray] = {}
    for curv in (True, False):
        def dahl_stream(u: np.ndarray, curv: bool = curv) -> np.ndarray:
            m = DahlModel(dahl_params(curv))
            m.reset_initialised()
            return simulate_dahl_plant(dahl_params(curv), u, m)

        a_v = 9.0 / 1.5
        for _ in range(3):
            u, y = _quasi_static_cycle(dahl_stream, a_v)
            width_d[curv], ku_d[curv] = loop_branches(u, y, grid)
            a_v = 9.0 / ku_d[curv]
    # the twin's
    from piezo_hil.models.dahl import THESIS_PARAMS
    ctx = B.BenchContext(opts, THESIS_PARAMS)
    try:
        ku_t = ctx.ku(10_000, -2.0, 9.0)
        b = copy.deepcopy(ctx.held(10_000, -2.0))
        try:
            b.configure(BridgeConfig(sample_rate_hz=10_000, safe_v=-2.0, **B.BENCH_BRIDGE))
            b.arm()
            u_t, y_t = _quasi_static_cycle(lambda uu: b.stream(uu).y_um, 9.0 / ku_t)
            b.disarm()
        finally:
            b.close()
    finally:
        ctx.close()
    width_t, ku_t2 = loop_branches(u_t, y_t, grid)
    out.append(f"9 µm minor loop from -2 V, 1 Hz: k_u twin {ku_t2:.3f}, Dahl {ku_d[True]:.3f} µm/V; width "
               "u_asc - u_desc × k_u (µm) at 10..90 % of the span:")
    out.append("  twin " + " ".join(f"{w * ku_t2:5.2f}" for w in width_t))
    out.append("  Dahl " + " ".join(f"{w * ku_d[True]:5.2f}" for w in width_d[True]))
    # the rows
    dyn = DahlStep()
    for curv, name, make in ((True, "displacement 1, thesis's settings", B.arc_disp(9.0)),
                             (True, "displacement (1,), k 7000", B.arc_disp_twin(9.0, (1,), 7000.0)),
                             (True, "no basis (amplitudes frozen), k 7000", _frozen_disp(7000.0)),
                             (True, "displacement (1,), k 6000", B.arc_disp_twin(9.0, (1,), 6000.0)),
                             # without h2..h4 the loop is steeper at its ends: k 7000 and 8000 diverge
                             (False, "displacement (1,), k 6000", B.arc_disp_twin(9.0, (1,), 6000.0)),
                             (False, "no basis (amplitudes frozen), k 6000", _frozen_disp(6000.0))):
        ctrl = make(None)                                            # type: ignore[arg-type]
        y, yd, u, th = dahl_track(ctrl, S9, seed=opts.seed, curvature=curv)
        e = (y - yd) * 1e3
        n2 = 2 * int(round(S9.period_s * 10_000))
        plant = "Dahl plant" if curv else "Dahl plant, h2..h4 = 0"
        line = (f"{plant:22s} | {name:38s} {np.abs(e).max():6.1f} / {math.sqrt(np.mean(e ** 2)):6.2f} / "
                f"{np.abs(e[-n2:]).max():6.2f}")
        res = type("R", (), {"y_um": y, "yd_um": yd})()
        line += " | " + decompose(res, S9.period_s, 10_000)
        line += "\n    " + span_bound(Run(y, yd, u, th, S9.period_s, 10_000, ctrl.cfg, dyn, ku_d[curv]))  # type: ignore[attr-defined]
        out.append(line)
    return "\n".join(out)


def d9k_rows() -> list[B.Row]:
    """The 9 µm displacement rows against k on twin 2.1.0: the thesis's settings (one harmonic, Γ
    of ``arc_disp``) at its k 8000 and below, and the twin-tuned harmonics 1, 2, 3 at k × Γ_h (the
    benchmark's row is k 6000, Γ_h 1e5: ``bench.D9_DISP``). Run with ``--periods 100`` to tell a
    loop that rings and settles from one that keeps oscillating (the rest's rms of the last 10)."""
    def row(name: str, make: object) -> B.Row:
        return B.Row("d9k", name, make, S9, 10_000, start_v=-2.0, anchor_offset_um=1.5)  # type: ignore[arg-type]

    def thesis_at(k: float) -> object:
        def make(c: B.RowContext) -> ARC:
            a = B.arc_disp(9.0)(c)
            return ARC(a.cfg.with_(k=k), a.basis)
        return make

    rows = [row(f"displacement 1, thesis's settings, k {k:g}", thesis_at(k))
            for k in (8000.0, 7500.0, 7250.0, 7000.0, 6000.0, 5000.0)]
    for k in (7000.0, 6000.0, 5000.0, 4000.0, 3500.0, 3000.0):
        for gh in ((5e4, 1e5, 2e5) if k in (7000.0, 6000.0) else (1e5,)):
            rows.append(row(f"displacement (1, 2, 3), k {k:g}, Γh {gh:g}",
                            B.arc_disp_twin(9.0, (1, 2, 3), k, gamma_h=gh)))
    return rows


PARTS = {"tri": tri_rows, "d9": d9_rows, "t33": t33_rows, "s10": s10_rows, "d9span": d9span_rows, "idb": idb_rows,
         "d9fix": d9fix_rows, "d9k": d9k_rows}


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
    ap.add_argument("--periods", type=float, default=20.0, help="periods per row (the benchmark's 20)")
    a = ap.parse_args(argv)
    opts = B.BenchOptions(init_rate_v_per_s=0.1 if a.init == "thesis" else 10.0,
                          hold_s=10.0 if a.init == "thesis" else 0.5, seed=a.seed, cost_ticks=10,
                          keep_results=True, periods=a.periods)
    for part in (p.strip() for p in a.part.split(",") if p.strip()):
        if part == "d9dahl":
            print(f"== d9dahl, seed {a.seed}, {a.init} initialisation ==")
            print(d9dahl(opts), flush=True)
            continue
        if part not in PARTS:
            ap.error(f"unknown part {part!r}; choose from {', '.join(PARTS)}, d9dahl")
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
                line += "\n    " + span_bound(Run.of_row(rr, run.context))
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
