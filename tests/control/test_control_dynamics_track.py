"""Dynamics identification and tracking through the Bridge, on the twin."""

from __future__ import annotations

import json

import numpy as np
import pytest

from piezo_hil.control.arc import ARC, ARCConfig
from piezo_hil.errors import ConfigError, FaultError, TrajectoryError
from piezo_hil.hal import open_bridge
from piezo_hil.identification.dynamics import (PhysicalRanges, arc_bounds, arc_config_from_ranges,
                                               frequency_response, load_controller_config, ranges_from_step,
                                               save_controller_config, step_response)
from piezo_hil.procedures.initialise import InitConfig
from piezo_hil.procedures.track import StartConfig, full_loop_initialise, track
from piezo_hil.trajectories import Sine

# a faster initialisation than the thesis's 0.1 V/s, to keep the tests short
QUICK_INIT = InitConfig(rate_v_per_s=10.0, hold_s=0.5)
QUICK_START = StartConfig(hold_s=0.2)


def test_bounds_from_the_thesis_ranges_reproduce_its_theta_bounds() -> None:
    lo, hi = arc_bounds(PhysicalRanges())          # ku 0.7-1.2, b0 0.6-0.9, τ 1-5 ms, offset 0.25
    thesis = ARCConfig.thesis_ch3()
    # §3.4.1 quotes them "roughly", rounded: agree within 4 %
    for a, b in zip(lo + hi, thesis.theta_min + thesis.theta_max):
        assert a == pytest.approx(b, rel=0.04)
    with pytest.raises(ConfigError, match="b0"):
        PhysicalRanges(b0=(0.9, 0.6))


def test_step_fit_finds_the_two_first_order_terms_on_the_twin() -> None:
    b = open_bridge("twin://?seed=2")
    full_loop_initialise(b, QUICK_INIT, QUICK_START, rate_hz=50_000)
    fit, t, y = step_response(b, step_v=2.0, rate_hz=50_000)
    b.close()
    # the thesis's stage: 0.82/(0.000152 s + 1) + 0.18/(0.00236 s + 1), ~1e-4 s delay (§3.2.2)
    assert fit.fast_fraction == pytest.approx(0.82, abs=0.05)
    assert fit.tau1_s == pytest.approx(1.52e-4, rel=0.3)
    assert fit.tau2_s == pytest.approx(2.36e-3, rel=0.3)
    assert 2e-5 < fit.delay_s < 2e-4
    assert fit.rms_residual_um < 0.05 * abs(fit.gain_um)
    r = ranges_from_step(fit)
    cfg = arc_config_from_ranges(r)
    lo, hi = arc_bounds(PhysicalRanges())
    assert all(abs(a - c) / abs(c) < 0.1 for a, c in zip(cfg.theta_min, lo))
    assert all(abs(a - c) / abs(c) < 0.1 for a, c in zip(cfg.theta_max, hi))


def test_frequency_response_shows_the_resonance_and_a_flat_low_band() -> None:
    b = open_bridge("twin://?seed=3")
    full_loop_initialise(b, QUICK_INIT, QUICK_START, rate_hz=50_000)
    fr = frequency_response(b, offsets_v=(0.0, 2.0), freqs_hz=(20, 100, 300, 1000, 4800, 5100, 5400, 5800, 6500),
                            settle_s=0.01, measure_s=0.01)
    b.close()
    assert fr.gain_um_per_v.shape == (2, 9)
    assert np.all(fr.gain_um_per_v > 0)
    # a resonance peak between 5 and 6 kHz, at every offset
    assert np.all((fr.peak_hz() >= 4800) & (fr.peak_hz() <= 5800))
    # the same response at every offset (fig. 3.4): gains within 10 % of each other
    g = fr.gain_um_per_v
    assert np.all(np.abs(g[0] / g[1] - 1.0) < 0.10)
    # gain falls by less than a third from 20 Hz to 300 Hz (this twin: about 18 %, with 31° of lag)
    dev, _ = fr.flat_below(300.0)
    assert dev < 0.33


def test_controller_config_round_trip_and_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    cfg = arc_config_from_ranges(PhysicalRanges())
    p = save_controller_config(tmp_path / "ctrl.json", cfg, {"step": {"tau2_s": 2.4e-3}})
    back, ident = load_controller_config(p)
    assert back == cfg and ident["step"]["tau2_s"] == 2.4e-3
    doc = json.loads(p.read_text())
    doc["arc"]["kappa"] = 1.0
    p.write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match="unknown key\\(s\\) in 'arc': \\['kappa'\\]"):
        load_controller_config(p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_controller_config(tmp_path / "nope.json")


def test_tracking_table_3_1_case_on_the_twin() -> None:
    b = open_bridge("twin://?seed=1")
    res = track(b, ARC(ARCConfig.thesis_ch3()), Sine(2.4, 100.0), rate_hz=50_000, periods=20,
                initialise=QUICK_INIT, start=QUICK_START)
    b.close()
    m = res.metrics["measured"]
    # the thesis: e_M 50.4, L2 7.08, e_F 10.3 nm; acceptance: within 1.5x of L2 and e_F
    assert m.e_F_nm < 15.5 and m.L2_nm < 10.6
    assert "true" in res.metrics and res.y_true_um is not None
    assert res.theta.shape == (10_000, 4)
    assert res.complete and not res.faults


def test_a_trajectory_out_of_range_is_refused_before_anything_moves() -> None:
    b = open_bridge("twin://?seed=1")
    with pytest.raises(TrajectoryError, match="above the top of the range"):
        track(b, ARC(ARCConfig.thesis_ch3()), Sine(14.0, 10.0), rate_hz=10_000, periods=2, initialise=None)
    assert b.config is not None
    # refused after anchoring, before servo mode began: the bridge is back to configured and disarmed
    assert b.phase in ("configured", "open")
    b.close()
    b = open_bridge("twin://?seed=1")
    with pytest.raises(TrajectoryError, match="faster than the limit of 500 um/s"):
        track(b, ARC(ARCConfig.thesis_ch3()), Sine(2.4, 100.0), rate_hz=10_000, periods=2, initialise=QUICK_INIT,
              v_max_um_s=500.0)
    with pytest.raises(TrajectoryError, match="spans 30 um, more than the stage's range"):
        track(b, ARC(ARCConfig.thesis_ch3()), Sine(30.0, 1.0), rate_hz=1_000, periods=2, initialise=QUICK_INIT)
    # these two were refused before the initialisation: the bridge was never even configured
    assert b.config is None


def test_a_fault_during_tracking_keeps_the_record(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    b = open_bridge("twin://?seed=1")
    calls = {"n": 0}
    real = b.servo_step

    def flaky(u: float):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 400:
            raise FaultError("watchdog expired (injected)", code=3, name="WATCHDOG")
        return real(u)

    monkeypatch.setattr(b, "servo_step", flaky)
    with pytest.raises(FaultError) as ei:
        track(b, ARC(ARCConfig.thesis_ch3()), Sine(2.4, 100.0), rate_hz=10_000, periods=5, initialise=None)
    part = ei.value.partial  # type: ignore[attr-defined]
    assert not part.complete and len(part.y_um) == 400 and "WATCHDOG" in part.faults[0]
    assert b.phase != "servo"
    b.close()


def test_tracking_publishes_every_tick_to_a_recorder(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import functools

    from piezo_hil.telemetry.mcap_sink import McapSink
    from piezo_hil.telemetry.publisher import Publisher

    ctrl = ARC(ARCConfig.thesis_ch3())
    b = open_bridge("twin://?seed=1")
    with Publisher([functools.partial(McapSink, str(tmp_path))]) as pub:
        rec = pub.begin_run("track", config={"controller": "arc"}, bridge_info=b.info.as_dict(),
                            term_names=ctrl.term_names, theta_names=ctrl.theta_names, sample_rate_hz=10_000)
        res = track(b, ctrl, Sine(2.4, 100.0), rate_hz=10_000, periods=3, initialise=QUICK_INIT, rec=rec)
        summary = rec.close()
    b.close()
    from dataclasses import replace

    from piezo_hil.procedures._session import through
    from piezo_hil.procedures.initialise import initialisation_waveform
    c = replace(QUICK_INIT, sample_rate_hz=10_000)      # from 0 V, then back up to the start (0 V), 1 s there
    n_init = (initialisation_waveform(c, start_v=0.0).size + through([0.0], c.bottom_v, c.rate_v_per_s, 10_000).size
              + 10_000)
    assert summary.lost == 0 and not summary.sink_errors
    assert summary.samples == n_init + res.y_um.size
    assert summary.events >= 3 and summary.path is not None
