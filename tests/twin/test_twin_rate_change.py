"""Changing the sample rate keeps the stage's physical state (the firmware relies on it)."""

from __future__ import annotations

import numpy as np

from firmware_sim.twin import Twin, load_twin_params


def _ramp_codes(twin: Twin, a_v: float, b_v: float, rate_v_per_s: float) -> np.ndarray:
    n = int(abs(b_v - a_v) / rate_v_per_s * twin.sample_rate_hz)
    return np.array([twin.dac_code(v) for v in np.linspace(a_v, b_v, n)], dtype=np.int64)


def test_rate_change_keeps_hysteresis_and_creep_state() -> None:
    params = load_twin_params("p753_e501")
    # the same history (up to 6 V and back to 1 V at 5 V/s), run at 10 kHz, then held at 50 kHz
    changed = Twin(params, 10_000, seed=3)
    for a, b in ((0.0, 6.0), (6.0, 1.0)):
        changed.run_block(_ramp_codes(changed, a, b, 5.0))
    y_at_change = changed.true_position_um
    t_at_change = changed.time_s
    changed.set_sample_rate(50_000)
    assert changed.true_position_um == y_at_change  # the state itself does not jump
    hold = np.full(5_000, changed.dac_code(1.0), dtype=np.int64)  # 0.1 s at 50 kHz
    y_changed = changed.run_block(hold).true_um
    assert abs(changed.time_s - (t_at_change + 0.1)) < 1e-9

    # reference: the same history run at 50 kHz throughout
    ref = Twin(params, 50_000, seed=3)
    for a, b in ((0.0, 6.0), (6.0, 1.0)):
        ref.run_block(_ramp_codes(ref, a, b, 5.0))
    y_ref = ref.run_block(hold).true_um

    # a fresh twin held at 1 V sits far below: the descending branch remembers 6 V
    fresh = Twin(params, 50_000, seed=3)
    y_fresh = fresh.run_block(np.full(5_000, fresh.dac_code(1.0), dtype=np.int64)).true_um
    assert abs(y_ref[-1] - y_fresh[-1]) > 0.3
    # the rate change loses nothing of that memory: within a few nm of the reference
    assert np.max(np.abs(y_changed - y_ref)) < 0.01


def test_rate_change_refuses_a_rate_out_of_range() -> None:
    twin = Twin(load_twin_params("p753_e501"), 10_000, seed=0)
    try:
        twin.set_sample_rate(500)
    except ValueError as exc:
        assert "500" in str(exc)
    else:
        raise AssertionError("a 500 Hz rate was accepted")
