"""Time harmonics adapted on a phase-turned basis (ψ_n from the identified dynamics): the regressor,
the ARC's use of it, and on the twin at 10 kHz the harmonics at and above the crossover converge
with ψ_n where eq. 3.15 as printed lets them grow; build.py wires it from a saved identification."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil.control.arc import ARCConfig
from piezo_hil.control.harmonic import TimeHarmonics, arc_time_harmonics, harmonic_adapt_phases
from piezo_hil.errors import ConfigError
from piezo_hil.hal import open_bridge
from piezo_hil.identification.dynamics import Identification, StepFit, with_identified_theta0
from piezo_hil.procedures.initialise import InitConfig
from piezo_hil.procedures.track import StartConfig, full_loop_initialise, track
from piezo_hil.trajectories import Sine

FIT = StepFit(3.1, 0.82, 1.56e-4, 2.44e-3, 1.03e-4, 0.01, 2.0)   # the twin's step (docs/control.md)
KU = 1.2                                                           # its 2.4 µm loop from 0 V


def test_the_adaptation_regressor_is_the_basis_turned_by_psi() -> None:
    psi = (0.3, -1.2)
    b = TimeHarmonics(100.0, (1, 3), psi)
    plain = TimeHarmonics(100.0, (1, 3))
    dt = 1e-4
    for k in range(7):
        ph = 2 * math.pi * 100.0 * k * dt
        got = b.values(0.0, 0.0, dt)
        assert got == pytest.approx(plain.values(0.0, 0.0, dt))
        want = [math.cos(ph + psi[0]), math.sin(ph + psi[0]), math.cos(3 * ph + psi[1]), math.sin(3 * ph + psi[1])]
        assert b.adapt == pytest.approx(want)
    with pytest.raises(ConfigError, match="one finite phase per harmonic"):
        TimeHarmonics(100.0, (1, 3), (0.1,))


def test_the_arc_adapts_on_the_turned_regressor() -> None:
    cfg = ARCConfig.thesis_ch4((1,))
    ref = (0.1, 50.0, 0.0)
    runs = {}
    for name, psi in (("none", None), ("zero", (0.0,)), ("half turn", (math.pi,))):
        c = arc_time_harmonics(100.0, (1,), cfg, psi)
        c.reset(0.0, 0.0)
        for _ in range(3):
            c.step(0.05, ref, 1e-4)
        runs[name] = c.theta
    assert runs["zero"] == pytest.approx(runs["none"])
    moved_none = np.subtract(runs["none"][4:], cfg.theta0[4:])
    moved_half = np.subtract(runs["half turn"][4:], cfg.theta0[4:])
    assert np.abs(moved_none).max() > 0
    assert moved_half == pytest.approx(-moved_none)
    assert runs["half turn"][:4] == pytest.approx(runs["none"][:4], rel=1e-3)


def test_psi_is_the_lag_of_the_closed_loop_path_and_grows_with_frequency() -> None:
    cfg = with_identified_theta0(ARCConfig.thesis_ch4(tuple(range(1, 10))).with_(k=3500.0), FIT, KU)
    psi = harmonic_adapt_phases(100.0, range(1, 10), cfg, FIT, KU, 10_000)
    deg = np.degrees(psi)
    assert np.all(np.diff(deg[1:]) < 0)                    # more lag the higher the harmonic
    assert -90 < deg[3] < 0 and deg[6] < -90               # 400 Hz inside ±90°, 700 Hz beyond


def _twin_run(psi_on: bool) -> float:
    hs = tuple(range(1, 10))
    base = ARCConfig.thesis_ch4(hs)
    cfg = base.with_(k=3500.0, gamma=(4.0, 4e5, 4e5, 2e6) + (3e5,) * 18, theta_min=base.theta_min[:4] + (-500.0,) * 18,
                     theta_max=base.theta_max[:4] + (500.0,) * 18, theta4_at_rest=True)
    cfg = with_identified_theta0(cfg, FIT, KU)
    psi = harmonic_adapt_phases(100.0, hs, cfg, FIT, KU, 10_000) if psi_on else None
    b = open_bridge("twin://?seed=2")
    try:
        full_loop_initialise(b, InitConfig(rate_v_per_s=10.0, hold_s=0.5), StartConfig(hold_s=0.5, rate_v_per_s=10.0),
                             rate_hz=10_000)
        res = track(b, arc_time_harmonics(100.0, hs, cfg, psi), Sine(2.4, 100.0), rate_hz=10_000, periods=20,
                    initialise=None, start=None, held_v=0.0)
    finally:
        b.close()
    lo, hi = np.array(cfg.theta_min), np.array(cfg.theta_max)
    assert np.all(res.theta >= lo - 1e-9) and np.all(res.theta <= hi + 1e-9)
    return res.metrics["measured"].e_F_nm


def test_on_the_twin_harmonics_beyond_the_crossover_converge_only_on_the_turned_basis() -> None:
    with_psi = _twin_run(True)
    without = _twin_run(False)
    assert with_psi < 6.0                                  # near the sensor-noise floor (3.5 nm)
    assert without > 10 * with_psi                         # eq. 3.15 as printed: 700-900 Hz pairs grow


def test_build_turns_the_harmonics_by_the_identified_phase() -> None:
    from piezo_hil.config import load_config
    from piezo_hil.procedures.build import build_controller, build_trajectory

    cfg = load_config(overrides={"controller.type": "arc_harmonic_time"})
    traj = build_trajectory(cfg)
    ident = Identification(FIT, KU)
    ctrl = build_controller(cfg, traj, None, ident)
    want = harmonic_adapt_phases(100.0, (1, 3, 5), ctrl.cfg, FIT, KU, 10_000)
    assert ctrl.basis.adapt_phase_rad == pytest.approx(want)
    assert ctrl.cfg.theta4_at_rest
    assert build_controller(cfg, traj).basis.adapt_phase_rad is None
    thesis = load_config(overrides={"controller.type": "arc_harmonic_time", "controller.harmonic_phase": "thesis"})
    assert build_controller(thesis, traj, None, ident).basis.adapt_phase_rad is None
