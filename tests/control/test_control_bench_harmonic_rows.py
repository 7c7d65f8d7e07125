"""The benchmark's pseudo-triangle, 9 µm, 10 µm and Table 3.3 rows: each builds the controller its
label and docstring say, from what was identified; and ARC + Dahl feedforward takes a harmonic
basis on top (the time harmonics pick up what the model leaves)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from piezo_hil import bench
from piezo_hil.control.arc import ARC, ARCConfig, ARCFeedforward, DisturbanceFeedforward, StageDynamicsInverse
from piezo_hil.control.harmonic import DisplacementHarmonics, TimeHarmonics
from piezo_hil.control.model_plant import ModelParams, ModelPlant
from piezo_hil.control.trajectory_filter import TrajectoryFilter
from piezo_hil.identification.dynamics import StepFit, theta0_from
from piezo_hil.models.dahl import THESIS_PARAMS, DahlModel
from piezo_hil.procedures.build import trajectory_span_um

FIT = StepFit(gain_um=3.11, fast_fraction=0.82, tau1_s=1.56e-4, tau2_s=2.44e-3, delay_s=1.03e-4,
              rms_residual_um=0.015, step_v=2.0)
KU = 1.21   # µm/V: what loop_slope gives for the triangle's 2.7 µm loop on the twin


class _Bench:
    """Stands in for BenchContext: what was identified, without a twin."""

    params = THESIS_PARAMS

    def __init__(self) -> None:
        self.ku_asked: list[tuple[int, float, float]] = []

    def step_fit(self) -> StepFit:
        return FIT

    def ku(self, rate_hz: int, start_v: float, span_um: float) -> float:
        self.ku_asked.append((rate_hz, start_v, span_um))
        return KU


def row(case: str, controller: str) -> bench.Row:
    rows = [r for r in bench.all_rows() if r.case == case and r.controller == controller]
    assert len(rows) == 1, [f"{r.case} | {r.controller}" for r in bench.all_rows() if r.case == case]
    return rows[0]


def build(r: bench.Row) -> tuple[Any, _Bench]:
    fake = _Bench()
    ctx = bench.RowContext(fake, r.rate_hz, r.start_v, trajectory_span_um(r.traj))  # type: ignore[arg-type]
    return r.make(ctx), fake


def clamped(th: tuple[float, ...], cfg: ARCConfig) -> tuple[float, ...]:
    return tuple(min(max(t, lo), hi) for t, lo, hi in zip(th, cfg.theta_min, cfg.theta_max))


def test_thesis_settings_rows_keep_the_thesis_settings() -> None:
    tri, _ = build(row(bench.TRI, "ARC + time harmonics 1,3,5, thesis's settings"))
    assert tri.cfg == ARCConfig.thesis_ch4((1, 3, 5))
    assert isinstance(tri.basis, TimeHarmonics) and tri.basis.harmonics == (1, 3, 5) and tri.basis.freq_hz == 50.0
    d9, _ = build(row(bench.D9, "ARC + displacement harmonic 1, thesis's settings"))
    assert isinstance(d9.basis, DisplacementHarmonics)
    assert d9.basis.harmonics == (1,) and d9.basis.period_um == 18.0   # one cycle of a 9 µm sine travels 18 µm
    assert d9.cfg.k == 8000.0 and d9.cfg.theta0[:4] == (1.6, 600.0, 600.0, 0.0)


def test_twin_tuned_triangle_row_uses_the_identified_theta0_and_phases_of_its_loop() -> None:
    from piezo_hil.control.harmonic import harmonic_adapt_phases

    r = row(bench.TRI, "ARC + time harmonics 1,3,…,19, twin-tuned, identified θ̂(0) and ψ_n")
    ctrl, fake = build(r)
    assert isinstance(ctrl, ARC) and not isinstance(ctrl, ARCFeedforward)
    hs = tuple(range(1, 20, 2))
    assert ctrl.basis.harmonics == hs and ctrl.basis.freq_hz == 50.0
    cfg = ctrl.cfg
    assert set(fake.ku_asked) == {(10_000, 0.0, r.traj.span_um)}      # k_u of the row's own loop
    assert cfg.theta0[:3] == clamped(theta0_from(FIT, KU)[:3], cfg)
    assert cfg.theta0[4:] == (0.0,) * 20 and cfg.theta4_at_rest
    assert cfg.k == 3500.0 and cfg.gamma == (4.0, 4e5, 4e5, 2e6) + (1e5,) * 20
    assert cfg.theta_min[4:] == (-500.0,) * 20 and cfg.theta_max[4:] == (500.0,) * 20
    assert (cfg.eps, cfg.d_max) == (1e10, 500.0)                        # §4.5.1's
    # each pair adapts on its basis turned by the phase of the path from v to e at its frequency
    assert ctrl.basis.adapt_phase_rad == harmonic_adapt_phases(50.0, hs, cfg, FIT, KU, 10_000)
    # 950 Hz is above the loop's crossover: there the path's phase is well past -90°
    assert abs(ctrl.basis.adapt_phase_rad[-1]) > math.pi / 2


def test_twin_tuned_sine_row_of_4_5_2_builds_the_harmonic_tuning() -> None:
    """§4.5.2's 2.4 µm sine row: harmonics 1..9 turned by ψ_n of its own loop, k and Γ of
    HarmonicTuning (re-tuned for twin 2.1.0: k 3750, γ4 1.5e6), identified θ̂(0)."""
    from piezo_hil.control.harmonic import harmonic_adapt_phases

    r = row(bench.T452, "ARC + time harmonics 1..9, twin-tuned, identified θ̂(0) and ψ_n")
    assert r.closed_floor and r.thesis == (33.6, 4.36, 3.07)
    ctrl, fake = build(r)
    hs = tuple(range(1, 10))
    assert ctrl.basis.harmonics == hs and ctrl.basis.freq_hz == 100.0
    assert set(fake.ku_asked) == {(10_000, 0.0, 2.4)}
    cfg = ctrl.cfg
    assert cfg.k == bench.TWIN_HARMONICS.k == 3750.0
    assert cfg.gamma == (4.0, 4e5, 4e5, 1.5e6) + (2e5,) * 18
    assert cfg.theta0[:3] == clamped(theta0_from(FIT, KU)[:3], cfg) and cfg.theta4_at_rest
    assert cfg.theta_min[4:] == (-500.0,) * 18 and cfg.theta_max[4:] == (500.0,) * 18
    assert ctrl.basis.adapt_phase_rad == harmonic_adapt_phases(100.0, hs, cfg, FIT, KU, 10_000)


def test_twin_tuned_9um_row() -> None:
    r = row(bench.D9, "ARC + time harmonics 1..5, twin-tuned, identified θ̂(0) and ψ_n")
    ctrl, fake = build(r)
    assert ctrl.basis.harmonics == (1, 2, 3, 4, 5) and ctrl.basis.freq_hz == 100.0
    assert set(fake.ku_asked) == {(10_000, -2.0, 9.0)}
    s = (2.4 / 9.0) ** 2
    assert ctrl.cfg.k == 3500.0
    for got, want in zip(ctrl.cfg.gamma, (8.0 * s, 8e5 * s, 8e5 * s, 2e6) + (3e5,) * 10):
        assert math.isclose(got, want)
    disp, _ = build(row(bench.D9, "ARC + displacement harmonics 1,2,3, twin-tuned"))
    assert isinstance(disp.basis, DisplacementHarmonics) and disp.basis.harmonics == (1, 2, 3)
    assert disp.cfg.k == 6000.0 and disp.cfg.theta4_at_rest and disp.cfg.theta0[:3] == (1.6, 600.0, 600.0)
    for got, want in zip(disp.cfg.gamma, (8.0 * s, 8e5 * s, 8e5 * s, 2e6) + (1e5,) * 6):
        assert math.isclose(got, want)
    assert disp.cfg.theta_min[4:] == (-500.0,) * 6 and disp.cfg.theta_max[4:] == (500.0,) * 6


def test_dahl_rows_drive_the_model_at_g_d_and_say_so() -> None:
    t33 = row("Table 3.3 profile (e), 50 kHz", "ARC + Dahl FF at g_d, identified θ̂(0)")
    assert t33.needs_dynamics
    ctrl, fake = build(t33)
    assert isinstance(ctrl, ARCFeedforward) and isinstance(ctrl.dynamics, StageDynamicsInverse)
    assert ctrl.basis is None and fake.ku_asked == []                   # k_u is the model's k, not a loop's
    want = theta0_from(FIT, THESIS_PARAMS.k)
    assert ctrl.cfg.theta0[:3] == clamped(want[:3], ctrl.cfg)
    assert math.isclose(ctrl.cfg.theta0[0], 1.0 / (FIT.fast_fraction * THESIS_PARAMS.k))   # inside the bounds
    assert ctrl.cfg.k == 6000.0 and ctrl.cfg.theta4_at_rest

    tri = row(bench.TRI, "ARC + time harmonics 1,3,…,7 + Dahl FF at g_d, twin-tuned")
    assert tri.needs_dynamics
    ctrl, _ = build(tri)
    assert isinstance(ctrl, ARCFeedforward) and isinstance(ctrl.dynamics, StageDynamicsInverse)
    assert isinstance(ctrl.basis, TimeHarmonics) and ctrl.basis.harmonics == (1, 3, 5, 7)
    assert ctrl.cfg.n_params == 12 and ctrl.cfg.k == 6000.0 and ctrl.cfg.gamma[4:] == (1e5,) * 8

    for case in (bench.D9, bench.S10):
        r = row(case, "ARC + Dahl FF at g_d = H⁻¹ y_d")
        assert r.needs_dynamics and isinstance(build(r)[0].dynamics, StageDynamicsInverse)


def test_every_harmonic_row_states_its_settings() -> None:
    """A row whose settings are not the thesis's says how they were found."""
    for r in bench.all_rows():
        if r.case in (bench.TRI, bench.D9) and "harmonic" in r.controller:
            assert "thesis's settings" in r.controller or "twin-tuned" in r.controller, r.controller


# --- ARC + Dahl feedforward with a harmonic basis on top --------------------------------------------
FS = 50_000
P = ModelParams(b0=0.82, ku=1.2, tau_s=2.36e-3)


def _reference(n: int, amp: float = 4.0) -> list[tuple[float, float, float]]:
    w = 2 * math.pi * 100
    f = TrajectoryFilter()
    f.reset(0.0, 0.0, 0.0, 0.0)
    return [tuple(f.step(amp * (1 - math.cos(w * i / FS)), amp * w * math.sin(w * i / FS),
                         amp * w * w * math.cos(w * i / FS), 1 / FS)) for i in range(n)]


def test_time_harmonics_on_top_of_dahl_feedforward_take_what_the_model_leaves() -> None:
    """The plant's hysteresis acts on g (before the dynamics, eq. 3.1); the Dahl model driven at y_d
    predicts it out of phase. Time harmonics added to ARC + FF remove a good part of the rest."""
    ref = _reference(20 * FS // 100)
    tau, b0 = P.tau_s, P.b0
    g, gs = ref[0][0], []
    for r in ref:                                  # g + b0 τ ġ = y_d + τ ẏ_d
        gs.append(g)
        g += (r[0] + tau * r[1] - g) / (b0 * tau) / FS
    truth = DahlModel(THESIS_PARAMS)
    truth.reset_initialised(0.0)
    uh = truth.hysteretic_v(np.array(gs))

    def e_f(hs: tuple[int, ...]) -> tuple[float, ARCFeedforward]:
        m = 2 * len(hs)
        b = ARCConfig.thesis_ch3()
        cfg = b.with_(theta0=b.theta0 + (0.0,) * m, theta_min=(0.9, 180.0, 220.0, -3000.0) + (-500.0,) * m,
                      theta_max=(2.4, 2400.0, 1670.0, 3000.0) + (500.0,) * m, gamma=b.gamma + (1e6,) * m, k=6000.0)
        model = DahlModel(THESIS_PARAMS)
        model.reset_initialised(0.0)
        ctrl = ARCFeedforward(cfg, DisturbanceFeedforward.from_dahl(model), basis=TimeHarmonics(100.0, hs) if hs else None)
        plant = ModelPlant(P, d_fn=lambda t: -P.ku * float(uh[min(int(round(t * FS)), len(uh) - 1)]))
        y = plant.settle(0.0)
        ctrl.reset(y, 0.0)
        es = []
        for r in ref:
            es.append(y - r[0])
            y = plant.step(ctrl.step(y, r, 1 / FS), 1 / FS)
        return max(abs(e) for e in es[-2 * FS // 100:]), ctrl

    alone, _ = e_f(())
    with_h, ctrl = e_f((1, 2, 3, 4, 5))
    assert with_h < 0.7 * alone, (with_h, alone)
    assert any(abs(a) > 1.0 for a in ctrl.theta[4:])                   # the amplitudes did adapt
    assert all(lo <= t <= hi for t, lo, hi in zip(ctrl.theta, ctrl.cfg.theta_min, ctrl.cfg.theta_max))


# --- the 9 µm displacement row on the twin -----------------------------------------------------------
def test_9um_displacement_row_settles_on_the_twin_where_k_7000_keeps_ringing() -> None:
    """Twin 2.1.0's 10 kHz loop lag leaves k 7000 (the row's 2.0.0 gain) ringing at about 1 kHz on
    the 9 µm loop's steep mid-branch; the row's k 6000 settles: the last 10 periods' error is periodic
    (what the basis leaves) plus a few nm of noise (quick initialisation, 20 periods)."""
    import copy

    r = row(bench.D9, "ARC + displacement harmonics 1,2,3, twin-tuned")
    held = bench.initialised_bridge(bench.BenchOptions(init_rate_v_per_s=10.0, hold_s=0.5, seed=3), 10_000, -2.0)
    try:
        def run(make: Any) -> tuple[float, float]:
            ctx = bench.RowContext(_Bench(), r.rate_hz, r.start_v, trajectory_span_um(r.traj))  # type: ignore[arg-type]
            b = copy.deepcopy(held)
            try:
                res = bench.track(b, make(ctx), r.traj, rate_hz=r.rate_hz, periods=20, initialise=None, start=None,
                                  held_v=r.start_v, anchor_offset_um=r.anchor_offset_um, bridge_opts=bench.BENCH_BRIDGE)
            finally:
                b.close()
            e = (res.y_um - res.yd_um)[-1000:].reshape(10, 100) * 1e3
            return res.metrics["measured"].e_F_nm, float(np.std(e - e.mean(axis=0)))

        e_f, aperiodic = run(r.make)
        assert aperiodic < 10.0 and e_f < 120.0, (e_f, aperiodic)
        e_f7, aperiodic7 = run(bench.arc_disp_twin(9.0, (1, 2, 3), 7000.0))
        assert aperiodic7 > 10 * aperiodic and e_f7 > 5 * e_f, (e_f7, aperiodic7)
    finally:
        held.close()
