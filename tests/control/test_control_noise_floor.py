"""Noise floors of e_F: the closed-loop floor is computed on the recorded measured error with e_F's
own windows; the linearised held loop (control/loop.py) is the ARC's, and obeys Bode's integral."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from piezo_hil import bench
from piezo_hil.control.arc import ARC, ARCConfig
from piezo_hil.control.loop import arc_hold_loop, bode_mean_log, noise_gain, step_fit_plant
from piezo_hil.errors import DataError
from piezo_hil.identification.dynamics import StepFit
from piezo_hil.metrics import closed_loop_floor, tracking_metrics, window_max_um
from piezo_hil.trajectories import Hold, Sine

FS = 10_000
FIT = StepFit(gain_um=3.11, fast_fraction=0.82, tau1_s=1.56e-4, tau2_s=2.44e-3, delay_s=1.03e-4,
              rms_residual_um=0.015, step_v=2.0)
KU = 1.2


def test_hold_is_constant_at_rest_with_the_period_it_stands_in_for() -> None:
    h = Hold(1.5, 0.01)
    y, yd, ydd = h.evaluate(np.linspace(0.0, 1.0, 11))
    assert np.all(y == 1.5) and not yd.any() and not ydd.any() and h.period_s == 0.01
    with pytest.raises(Exception, match="period_s"):
        Hold(0.0, 0.0)


def test_closed_loop_floor_takes_e_F_over_the_rows_last_two_periods_and_the_windows_after_settling() -> None:
    period, n_per = 0.01, 100
    t = np.arange(40 * n_per) / FS
    yd = np.full(t.size, 2.0)
    rng = np.random.default_rng(3)
    y = yd + 1e-3 * rng.choice([-1.0, 1.0], t.size)     # ±1 nm
    y[19 * n_per] += 4e-3                               # in the row's last two periods: e_F 5 nm
    y[30 * n_per] += 9e-3                               # after the row: in one window only
    y[5] += 50e-3                                       # before settling: in no window
    fl = closed_loop_floor(t, y, yd, period, row_duration_s=20 * period, settle_s=10 * period)
    assert fl.e_F_nm == pytest.approx(tracking_metrics(t[:20 * n_per], y[:20 * n_per], yd[:20 * n_per], period).e_F_nm)
    assert fl.e_F_nm == pytest.approx(5.0)
    assert fl.windows == 15                             # (40 - 10) periods in windows of two
    want = window_max_um((y - yd)[10 * n_per:], FS, 2 * period, remove_mean=False) * 1e3
    assert fl.window_mean_nm == pytest.approx(float(np.mean(want)))
    assert fl.window_max_nm == pytest.approx(10.0) and fl.window_min_nm == pytest.approx(1.0)
    # a constant offset of the error counts (e_F does not remove a mean); the open-loop floor does
    fl2 = closed_loop_floor(t, y + 3e-3, yd, period, 20 * period, 10 * period)
    assert fl2.window_min_nm == pytest.approx(4.0)
    with pytest.raises(DataError, match="shorter than the row"):
        closed_loop_floor(t[:1000], y[:1000], yd[:1000], period, 20 * period, 0.0)


class _Ctx:
    """What bench.closed_loop_floor asks of a RowContext: the rate and the start input."""

    rate_hz = FS
    start_v = 0.0


def test_bench_closed_loop_floor_holds_the_start_on_the_twin_and_uses_the_measured_error() -> None:
    opts = bench.BenchOptions(init_rate_v_per_s=10.0, hold_s=0.5, seed=4)
    held = bench.initialised_bridge(opts, FS, 0.0)
    try:
        make = lambda _c: ARC(ARCConfig.thesis_ch3().with_(k=3500.0, theta0=(1.0, 420.0, 500.0, 0.0),  # noqa: E731
                                                          theta4_at_rest=True))
        keep: dict = {}
        fl = bench.closed_loop_floor(make, _Ctx(), copy.deepcopy(held), Sine(2.4, 100.0), periods=10, keep=keep)
        res = keep["result"]
        assert res.t_s.size == 20 * 100                       # twice the row's periods
        assert np.all(res.yd_um == res.y0_um)                 # held where the measured start was
        n_row = 10 * 100
        e_meas = (res.y_um - res.yd_um)[:n_row]
        assert fl.e_F_nm == pytest.approx(float(np.max(np.abs(e_meas[-2 * 100:]))) * 1e3)
        e_true = (res.y_true_um - res.yd_um)[:n_row]
        assert fl.e_F_nm != pytest.approx(float(np.max(np.abs(e_true[-2 * 100:]))) * 1e3)
        assert fl.windows == 7                                # 15 periods after settling (half the row): 7 windows
        # no feedback loop is quieter than the sensor noise (Bode): the hold's error RMS is at least
        # that of the open-loop record of the same twin
        y = bench.held_record_um(copy.deepcopy(held), FS, 0.0, hold_s=1.0, settle_s=0.2)
        w = y.reshape(-1, 200)
        sigma = float(np.sqrt(np.mean((w - w.mean(axis=1, keepdims=True)) ** 2))) * 1e3
        assert 1.0 < sigma < 1.5
        assert fl.rms_nm > 0.97 * sigma
        assert fl.window_mean_nm > bench.noise_floor_nm(copy.deepcopy(held), FS, 0.0, hold_s=1.0, settle_s=0.2) * 0.95
    finally:
        held.close()


def _twin_tuned() -> tuple[ARC, tuple[float, ...]]:
    from piezo_hil.control.harmonic import arc_time_harmonics, harmonic_adapt_phases
    from piezo_hil.identification.dynamics import with_identified_theta0

    tuning = bench.TWIN_HARMONICS
    cfg = with_identified_theta0(tuning.config(), FIT, KU).with_(theta4_at_rest=True)
    psi = harmonic_adapt_phases(100.0, tuning.harmonics, cfg, FIT, KU, FS)
    return arc_time_harmonics(100.0, tuning.harmonics, cfg, psi), psi


def _sensitivity(ctrl: ARC, psi: tuple[float, ...], f: np.ndarray, x1: float, x2: float = 0.0) -> np.ndarray:
    p = step_fit_plant(f, FIT, KU, FS)
    return 1.0 / (1.0 + arc_hold_loop(f, ctrl.cfg, p, FS, ctrl.basis.harmonics, 100.0, psi, x1_um=x1, x2_v=x2))


def test_bode_integral_of_the_held_twin_tuned_loop_is_zero_so_noise_is_amplified() -> None:
    ctrl, psi = _twin_tuned()
    n = 1 << 15
    f = np.fft.rfftfreq(n, 1.0 / FS)[1:]                  # S(1) = 0: the integrators
    S = _sensitivity(ctrl, psi, f, x1=1.0)
    assert abs(bode_mean_log(S)) < 2e-3                   # mean ln|S| = 0 (stable, strictly proper)
    assert noise_gain(S) > 1.0                            # Jensen: mean |S|² ≥ exp(2 mean ln|S|) = 1
    assert np.min(np.abs(S[np.argmin(np.abs(f - 300.0))])) < 0.05   # a resonator's notch at 300 Hz
    # a faster loop, still stable, pushes the noise up more (the waterbed): k 5000 against the row's 3750
    assert ctrl.cfg.k < 5000.0
    fast = ARC(ctrl.cfg.with_(k=5000.0), ctrl.basis)
    S8 = _sensitivity(fast, psi, f, x1=1.0)
    assert abs(bode_mean_log(S8)) < 2e-3 and noise_gain(S8) > noise_gain(S)


def test_held_arc_on_the_step_fit_plant_amplifies_white_noise_as_the_linearised_loop_predicts() -> None:
    """The real ARC (9 harmonic pairs turned by ψ_n) holding a linear plant with exactly step_fit_plant's
    dynamics, white sensor noise: RMS(e)/σ is √mean|S|² of arc_hold_loop."""
    ctrl, psi = _twin_tuned()
    y_off = 1.0                                           # the plant's output at u = 0: x1 ≠ 0 at the hold
    dt = 1.0 / FS
    terms = [(w, math.exp(-dt / tau)) for w, tau in ((FIT.fast_fraction, FIT.tau1_s), (1 - FIT.fast_fraction, FIT.tau2_s))]
    d = FIT.delay_s / dt
    nd, phi = int(d), d - int(d)
    sigma = 1.2e-3
    rng = np.random.default_rng(7)
    steps = 30_000
    noise = rng.standard_normal(steps) * sigma
    x = [0.0, 0.0]
    hist = [y_off] * (nd + 2)
    ctrl.reset(y_off + noise[0], 0.0)
    es = []
    for k in range(steps):
        y_true = (1 - phi) * hist[-1 - nd] + phi * hist[-2 - nd]
        y_meas = y_true + noise[k]
        u = ctrl.step(y_meas, (y_off, 0.0, 0.0), dt)
        es.append(y_meas - y_off)
        for i, (w, al) in enumerate(terms):
            x[i] = al * x[i] + w * (1 - al) * u
        hist.append(y_off + KU * (x[0] + x[1]))
        hist.pop(0)
    e = np.array(es[5000:])
    got = float(np.sqrt(np.mean((e - e.mean()) ** 2)) / sigma)
    f = np.fft.rfftfreq(1 << 14, dt)[1:]
    want = noise_gain(_sensitivity(ctrl, psi, f, x1=y_off))
    assert got == pytest.approx(want, rel=0.04), (got, want)
    assert got > 1.05


def test_tracking_noise_floor_keeps_the_noise_and_drops_what_two_runs_share() -> None:
    from piezo_hil.metrics import tracking_noise_floor

    n_per = 100
    t = np.arange(20 * n_per) / FS
    periodic = 0.02 * np.sin(2 * np.pi * 100.0 * t) + 0.005 * np.cos(2 * np.pi * 700.0 * t)   # 20 + 5 nm
    rng = np.random.default_rng(11)
    na, nb = rng.standard_normal((2, t.size)) * 1.2e-3
    fl = tracking_noise_floor(periodic + na, periodic + nb, FS, 0.01, last_periods=10)
    d = (na - nb)[-10 * n_per:] / math.sqrt(2.0)
    assert fl.windows == 5
    assert fl.rms_nm == pytest.approx(float(np.sqrt(np.mean(d * d))) * 1e3)
    assert fl.e_F_nm == pytest.approx(float(np.max(np.abs(d[-2 * n_per:]))) * 1e3)
    assert 1.0 < fl.rms_nm < 1.4 and fl.window_max_nm < 6.0         # the 25 nm residual is gone
    with pytest.raises(DataError, match="periods"):
        tracking_noise_floor(na[:500], nb[:500], FS, 0.01, last_periods=10)


def test_partner_twin_has_the_same_state_and_another_noise_and_its_rerun_isolates_the_noise() -> None:
    from piezo_hil.hal import BridgeConfig

    opts = bench.BenchOptions(init_rate_v_per_s=10.0, hold_s=0.5, seed=2)
    a, b = bench.initialised_bridge(opts, FS, 0.0), bench.partner_bridge(opts, FS, 0.0)
    try:
        recs = []
        for br in (copy.deepcopy(a), copy.deepcopy(b)):
            br.configure(BridgeConfig(sample_rate_hz=FS, safe_v=0.0, **bench.BENCH_BRIDGE))
            br.arm()
            recs.append(br.stream(np.linspace(0.0, 0.5, 500)))
            br.disarm()
            br.close()
        assert np.array_equal(recs[0].true_um, recs[1].true_um)                   # the same stage state
        assert 1.3 < np.std(recs[0].y_um - recs[1].y_um) * 1e3 < 2.1              # √2 σ of independent noise
        # the ARC alone leaves a periodic residual (e_F ≫ noise); the rerun with the other noise keeps
        # only the noise of it
        make = lambda _c: ARC(ARCConfig.thesis_ch3().with_(k=3500.0, theta0=(1.0, 420.0, 500.0, 0.0),  # noqa: E731
                                                          theta4_at_rest=True))
        sine = Sine(2.4, 100.0)
        res = bench.track(copy.deepcopy(a), make(_Ctx()), sine, rate_hz=FS, periods=10, initialise=None, start=None,
                          held_v=0.0, bridge_opts=bench.BENCH_BRIDGE)
        tn = bench.tracking_noise(make, _Ctx(), copy.deepcopy(b), sine, 10, 0.0, res)
        assert tn.windows == 5
        e_f = res.metrics["measured"].e_F_nm
        assert e_f > 8.0 and tn.window_mean_nm < 0.6 * e_f, (e_f, tn)
        assert 1.0 < tn.rms_nm < 2.5
    finally:
        a.close()
        b.close()
