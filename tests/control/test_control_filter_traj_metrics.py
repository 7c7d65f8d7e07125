"""Trajectory filter (eq. 3.24), trajectories with analytic derivatives and their validator, metrics (§3.4.3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil import trajectories as tr
from piezo_hil.control.trajectory_filter import TrajectoryFilter
from piezo_hil.errors import ConfigError, DataError, TrajectoryError
from piezo_hil.metrics import tracking_metrics, tracking_metrics_pair


# --- trajectory filter -------------------------------------------------------
def test_filter_starts_at_the_stage_and_decays_exactly_whatever_dt() -> None:
    wn = 2 * math.pi * 100
    e0, ed0 = 0.7, -30.0                        # stage 0.7 µm off the reference, moving
    def analytic(t: float) -> float:
        return (e0 + (ed0 + wn * e0) * t) * math.exp(-wn * t)
    for dt in (1e-3, 2e-5):
        f = TrajectoryFilter()
        yr = lambda t: 1.2 * (1 - math.cos(wn * t / 2))          # a smooth reference
        yrd = lambda t: 1.2 * wn / 2 * math.sin(wn * t / 2)
        yrdd = lambda t: 1.2 * (wn / 2) ** 2 * math.cos(wn * t / 2)
        f.reset(yr(0) + e0, yrd(0) + ed0, yr(0), yrd(0))
        n = int(round(0.01 / dt))
        for i in range(n + 1):
            t = i * dt
            r = f.step(yr(t), yrd(t), yrdd(t), dt)
            if i == 0:
                assert r.yd_um == pytest.approx(yr(0) + e0, abs=1e-15)
                assert r.yd_dot_um_s == pytest.approx(yrd(0) + ed0, abs=1e-12)
            assert r.yd_um - yr(t) == pytest.approx(analytic(t), abs=1e-12)
            # eq. 3.24 holds: the residual of the ODE is zero at every sample
            lhs = r.yd_ddot_um_s2 + 2 * wn * r.yd_dot_um_s + wn * wn * r.yd_um
            rhs = yrdd(t) + 2 * wn * yrd(t) + wn * wn * yr(t)
            assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-6)


def test_filter_underdamped_matches_matrix_exponential() -> None:
    from scipy.linalg import expm

    from piezo_hil.control.trajectory_filter import _expm2
    for zeta in (0.3, 1.0, 1.7):
        wn, dt = 600.0, 1e-4
        ref = expm(np.array([[0, 1], [-wn * wn, -2 * zeta * wn]]) * dt).ravel()
        assert np.allclose(_expm2(zeta, wn, dt), ref, rtol=1e-10, atol=1e-12)


def test_filter_rejects_bad_settings() -> None:
    with pytest.raises(ConfigError, match="zeta"):
        TrajectoryFilter(zeta=0.0)


# --- trajectories --------------------------------------------------------------
CASES = [tr.Sine(2.4, 100.0), tr.table_3_2("b"), tr.table_3_2("f"), tr.PseudoTriangle(),
         tr.Square(0.0, 2.4, 0.1), tr.Steps([0.0, 0.01, 0.03], [0.0, 1.0, 0.5])]


@pytest.mark.parametrize("traj", CASES, ids=lambda c: c.name)
def test_analytic_derivatives_match_finite_differences(traj: tr.Trajectory) -> None:
    t = np.linspace(0.0, 0.2, 200_001)
    h = t[1] - t[0]
    y, yd, ydd = traj.evaluate(t)
    num_d = (y[2:] - y[:-2]) / (2 * h)
    num_dd = (yd[2:] - yd[:-2]) / (2 * h)
    scale_d = np.max(np.abs(yd)) + 1e-9
    scale_dd = np.max(np.abs(ydd)) + 1e-9
    assert np.max(np.abs(num_d - yd[1:-1])) < 1e-3 * scale_d
    # ÿ may jump (pseudo-triangle, shaped steps): compare away from the jumps
    ok = np.abs(num_dd - ydd[1:-1]) < 1e-3 * scale_dd
    assert ok.mean() > 0.999


def test_table_3_2_profiles_and_periods() -> None:
    periods = {k: tr.table_3_2(k).period_s for k in "abcdef"}
    assert periods == pytest.approx({"a": 0.1, "b": 1.0, "c": 0.02, "d": 0.2, "e": 0.01, "f": 0.1})
    for k in "abcdef":
        y, yd, _ = tr.table_3_2(k).evaluate(np.array([0.0]))
        assert y[0] == pytest.approx(0.0) and yd[0] == pytest.approx(0.0)
    with pytest.raises(ConfigError, match="unknown profile"):
        tr.table_3_2("g")


def test_pseudo_triangle_shape() -> None:
    p = tr.PseudoTriangle(cv_span_um=2.4, freq_hz=50.0, cv_fraction=0.8)
    t = np.arange(0, 0.02, 1e-6)
    y, yd, _ = p.evaluate(t)
    const = np.isclose(np.abs(yd), p.V)
    assert const.mean() == pytest.approx(0.8, abs=1e-3)        # constant velocity 80 % of the period
    assert np.ptp(y[const & (yd > 0)]) == pytest.approx(2.4, abs=1e-3)


def test_from_samples_differentiates_noisy_data() -> None:
    rng = np.random.default_rng(0)
    t = np.linspace(0, 0.05, 2001)
    w = 2 * np.pi * 50
    y = 1.2 * (1 - np.cos(w * t)) + rng.normal(0, 0.002, t.size)
    traj = tr.FromSamples(t, y)
    tt = np.linspace(0.005, 0.045, 500)
    _, yd, _ = traj.evaluate(tt)
    true_d = 1.2 * w * np.sin(w * tt)
    assert np.max(np.abs(yd - true_d)) < 0.05 * np.max(np.abs(true_d))


def test_from_file_and_its_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "traj.csv"
    t = np.linspace(0, 0.1, 101)
    p.write_text("t_s,y_um\n" + "".join(f"{a},{np.sin(a * 20)}\n" for a in t))
    traj = tr.from_file(p)
    assert traj.sample(0.05)[0] == pytest.approx(math.sin(1.0), abs=1e-3)
    p.write_text("time,pos\n0,1\n")
    with pytest.raises(DataError, match="needs columns 't_s' and 'y_um'"):
        tr.from_file(p)
    with pytest.raises(DataError, match="not strictly increasing at row 3"):
        tr.FromSamples(np.array([0, 1, 2, 2, 4, 5.0]), np.zeros(6))
    with pytest.raises(DataError, match="NaN"):
        tr.FromSamples(np.array([0, 1, 2, 3, 4, 5.0]), np.array([0, 1, np.nan, 0, 0, 0]))


def test_validator_refuses_out_of_range_and_too_fast() -> None:
    lim = tr.TrajectoryLimits(y_min_um=-1.0, y_max_um=12.0, v_max_um_s=2000.0)
    ref = tr.check_trajectory(tr.Sine(2.4, 100.0), 0.05, 50_000, lim)
    assert ref.y_um.size == 2500 and ref.period_s == pytest.approx(0.01)
    with pytest.raises(TrajectoryError, match="above the top of the range, 12 um"):
        tr.check_trajectory(tr.Sine(14.0, 1.0), 1.0, 1000, lim)
    with pytest.raises(TrajectoryError, match="below the bottom"):
        tr.check_trajectory(tr.Sine(2.0, 1.0, base_um=-1.5), 1.0, 1000, lim)
    with pytest.raises(TrajectoryError, match="faster than the limit of 2000 um/s"):
        tr.check_trajectory(tr.Sine(10.0, 100.0), 0.05, 50_000, lim)
    with pytest.raises(TrajectoryError, match="accelerating"):
        tr.check_trajectory(tr.Sine(2.4, 100.0), 0.05, 50_000,
                            tr.TrajectoryLimits(-1.0, 12.0, 2000.0, a_max_um_s2=1e5))


# --- metrics -------------------------------------------------------------------
def test_metrics_on_known_errors() -> None:
    t = np.arange(0, 0.1, 1e-5)
    yd = 1.2 * (1 - np.cos(2 * np.pi * 100 * t))
    e = 0.01 * np.sin(2 * np.pi * 1000 * t) + np.where(t < 0.01, 0.05, 0.0)
    m = tracking_metrics(t, yd + e, yd, period_s=0.01)
    assert m.e_M_nm == pytest.approx(60.0, rel=1e-3)
    assert m.e_F_nm == pytest.approx(10.0, rel=1e-3)             # last two periods only
    l2 = math.sqrt((0.01**2 / 2) + 0.05**2 * 0.1)                 # sine rms² + step's share
    assert m.L2_nm == pytest.approx(l2 * 1e3, rel=0.02)
    assert m.max_error_pct == pytest.approx(100 * 0.06 / 2.4, rel=1e-3)
    assert m.mse_um2 == pytest.approx(np.mean(e * e))
    pair = tracking_metrics_pair(t, yd + e, yd, yd, 0.01)
    assert pair["true"].e_M_nm == 0.0 and pair["measured"].e_M_nm > 0
    with pytest.raises(DataError, match="shorter than two periods"):
        tracking_metrics(t, yd, yd, period_s=0.06)
