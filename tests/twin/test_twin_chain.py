"""The whole chain: determinism, step/run_block agreement, truth, bad input, calibration helpers."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.twin import Twin, load_twin_params

P = load_twin_params("p753_e501")


def _codes(twin: Twin, n: int, seed: int = 0) -> np.ndarray:
    """A mixed test input: slow ramp, steps and a fast sine (amplifier input V -> codes)."""
    t = np.arange(n) / twin.sample_rate_hz
    rng = np.random.default_rng(seed)
    u = 1.0 + 2.0 * np.sin(2 * np.pi * 30 * t) + 0.05 * np.sin(2 * np.pi * 2000 * t)
    u[n // 3: n // 2] += 3.0
    u += 0.01 * rng.standard_normal(n)
    return np.array([twin.dac_code(x) for x in u])


@pytest.mark.parametrize("fs", [10_000, 50_000])
def test_step_and_run_block_agree(fs: int) -> None:
    a = Twin(P, fs, seed=11)
    b = Twin(P, fs, seed=11)
    codes = _codes(a, 30_000)
    stepped = [a.step(int(c)) for c in codes[:10_000]]
    truth = [a.true_position_um]
    blk = b.run_block(codes[:10_000])
    got = np.array([s[0] for s in stepped])
    diff = np.abs(got - blk.adc_codes)
    assert diff.max() <= 1 and np.count_nonzero(diff) <= 5
    assert np.array_equal([s[1] for s in stepped], blk.saturated)
    assert truth[0] == pytest.approx(blk.true_um[-1], abs=1e-9)
    # and they continue in step after switching modes (state handed over exactly)
    blk2 = a.run_block(codes[10_000:20_000])
    stepped2 = np.array([b.step(int(c))[0] for c in codes[10_000:20_000]])
    assert np.count_nonzero(stepped2 != blk2.adc_codes) <= 5
    assert a.time_s == pytest.approx(b.time_s) == pytest.approx(20_000 / fs)
    assert a.true_position_um == pytest.approx(b.true_position_um, abs=1e-9)


def test_seed_makes_runs_repeatable_and_blocks_compose() -> None:
    codes = _codes(Twin(P, 20_000), 150_000)  # crosses noise chunk boundaries
    codes[90_000:90_050] = Twin(P, 20_000).dac_code(11.0)  # a jump the current limit slows
    one = Twin(P, 20_000, seed=5).run_block(codes)
    tw = Twin(P, 20_000, seed=5)
    cuts = [0, 7, 1000, 1001, 33_333, 65_536, 90_010, 90_049, 120_000, codes.size]
    parts = [tw.run_block(codes[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]
    # however a signal is cut into blocks, the codes and the truth are bit-identical
    np.testing.assert_array_equal(one.adc_codes, np.concatenate([p.adc_codes for p in parts]))
    np.testing.assert_array_equal(one.true_um, np.concatenate([p.true_um for p in parts]))
    again = Twin(P, 20_000, seed=5).run_block(codes)
    assert np.array_equal(one.adc_codes, again.adc_codes)
    other = Twin(P, 20_000, seed=6).run_block(codes)
    assert not np.array_equal(one.adc_codes, other.adc_codes)
    # the noise changes the codes, not the truth
    np.testing.assert_array_equal(one.true_um, other.true_um)


def test_measured_follows_truth_within_noise_and_delay() -> None:
    tw = Twin(P, 50_000, seed=2)
    blk = tw.run_block(np.full(20_000, tw.dac_code(2.0)))
    cal = tw.calibration
    y = np.array([cal.adc_um(int(c)) for c in blk.adc_codes])
    err = y[-5000:] - blk.true_um[-5000:]
    assert abs(err.mean()) < 0.002 and 0.0009 < err.std() < 0.0016


def test_saturation_is_flagged_not_hidden() -> None:
    tw = Twin(P, 10_000, seed=1)
    u = np.concatenate([np.linspace(0, 10, 50_000), np.full(1000, 10.0)])
    blk = tw.run_block(np.array([tw.dac_code(x) for x in u]))
    assert blk.saturated[-1] and blk.adc_codes[-1] == tw.calibration.adc_code_max
    assert blk.true_um[-1] > 12.5  # the stage moves on, the reading does not
    assert not blk.saturated[:10_000].any()


def test_bad_input_is_refused() -> None:
    tw = Twin(P, 10_000, seed=0)
    with pytest.raises(ValueError, match="65536"):
        tw.step(65536)
    with pytest.raises(ValueError, match="integer"):
        tw.step(1.5)  # type: ignore[arg-type]
    assert tw.step(np.int64(30000)) == Twin(P, 10_000, seed=0).step(30000)
    tw = Twin(P, 10_000, seed=0)
    with pytest.raises(ValueError, match="-1"):
        tw.run_block(np.array([0, -1]))
    with pytest.raises(ValueError, match="integers"):
        tw.run_block(np.array([0.5]))
    with pytest.raises(ValueError, match="sample_rate_hz"):
        Twin(P, 10, seed=0)
    with pytest.raises(ValueError, match="seed"):
        Twin(P, 10_000, seed=-1)
    assert tw.samples == 0  # nothing ran


def test_calibration_helpers_round_trip() -> None:
    tw = Twin("p753_e501", 10_000, seed=0)
    cal = tw.calibration
    assert cal.u_min_v <= -2.0 and cal.u_max_v >= 12.0
    assert cal.y_max_um == pytest.approx(12.0, abs=1e-3)
    assert tw.dac_volts(tw.dac_code(1.5)) == pytest.approx(1.5, abs=cal.dac_lsb_v)
    assert tw.adc_um(0) == 0.0 and tw.adc_volts(cal.adc_code_max) == pytest.approx(10.0, abs=1e-3)
    assert cal.amplifier_gain == 10.0


def test_a_second_stage_file_with_other_part_counts_runs() -> None:
    """Another stage: one Preisach term, three relaxation terms, one mode, an instantaneous
    lattice share; step and run_block still agree and a held input settles on the static curve."""
    import dataclasses

    h = dataclasses.replace(P.hysteresis, term_density_um_per_v2=(0.004,), term_skew_per_v=(0.01,),
                            term_decay_v=(30.0,), term_shoulder=(0.5,), lattice_um_per_v=(0.1,),
                            lattice_instant_fraction=0.3, offset_um=0.0)
    r = dataclasses.replace(P.relaxation, tau_s=(2e-4, 3e-3, 1.0), weight=(0.8, 0.15, 0.05))
    m = dataclasses.replace(P.mechanics, mode_hz=(8000.0,), damping=(0.05,), residue=(1.0,))
    p2 = dataclasses.replace(P, name="other", hysteresis=h, relaxation=r, mechanics=m)
    a, b = Twin(p2, 20_000, seed=3), Twin(p2, 20_000, seed=3)
    codes = _codes(a, 8000)
    sa = np.array([a.step(int(c))[0] for c in codes])
    sb = b.run_block(codes).adc_codes
    assert np.count_nonzero(sa != sb) <= 5 and np.abs(sa - sb).max() <= 1
    held = b.run_block(np.full(200_000, b.dac_code(3.0)))  # 10 s: 10 time constants of the slowest
    assert held.true_um[-1] == pytest.approx(b.static_output_um(), abs=1e-4)


def test_noise_drawn_ahead_in_pieces_matches_blocks_across_chunk_boundaries() -> None:
    """Stepping draws each next noise chunk ahead in pieces (no multi-ms stall at a boundary);
    the samples must still be exactly those of the block path, also when the two are mixed and a
    chunk is reached before it was drawn ahead in full."""
    from firmware_sim.physics.sensor import NOISE_CHUNK
    n = 2 * NOISE_CHUNK + 5_000
    a = Twin(P, 50_000, seed=3)
    b = Twin(P, 50_000, seed=3)
    codes = np.full(n, a.dac_code(2.0))
    stepped = np.array([a.step(int(c))[0] for c in codes])         # full draw-ahead at both boundaries
    cut1, cut2 = NOISE_CHUNK // 2, NOISE_CHUNK + 1_000
    mixed = np.concatenate([b.run_block(codes[:cut1]).adc_codes,
                            [b.step(int(c))[0] for c in codes[cut1:cut2]],   # boundary 1: partly drawn
                            b.run_block(codes[cut2:]).adc_codes])
    block = Twin(P, 50_000, seed=3).run_block(codes).adc_codes
    around = np.r_[NOISE_CHUNK - 300: NOISE_CHUNK + 300, 2 * NOISE_CHUNK - 300: 2 * NOISE_CHUNK + 300]
    for got in (stepped, mixed):
        diff = np.abs(got - block)
        assert diff.max() <= 1 and np.count_nonzero(diff) <= 10
        assert np.array_equal(got[around], block[around])
    assert np.std(np.diff(block[around])) > 2.0      # the noise is visible in codes, so a wrong draw would show


def test_noise_buffers_reused_across_many_chunks_and_copies_continue_identically() -> None:
    """The step path swaps two chunk buffers instead of allocating one per chunk; from the third
    chunk on a buffer is drawn into again, and every chunk must still be exactly the block path's.
    A deep copy taken mid-chunk (the memoryview is rebuilt) continues with the same samples."""
    import copy

    from firmware_sim.physics.sensor import NOISE_CHUNK
    n = 4 * NOISE_CHUNK + 2_000
    a = Twin(P, 50_000, seed=5)
    codes = np.full(n, a.dac_code(2.0))
    cut = 3 * NOISE_CHUNK + 700
    first = [a.step(int(c))[0] for c in codes[:cut]]
    b = copy.deepcopy(a)
    rest_a = [a.step(int(c))[0] for c in codes[cut:]]
    rest_b = [b.step(int(c))[0] for c in codes[cut:]]
    assert rest_a == rest_b
    stepped = np.array(first + rest_a)
    block = Twin(P, 50_000, seed=5).run_block(codes).adc_codes
    edges = np.concatenate([np.r_[k * NOISE_CHUNK - 200: k * NOISE_CHUNK + 200] for k in (1, 2, 3, 4)])
    diff = np.abs(stepped - block)
    assert diff.max() <= 1 and np.count_nonzero(diff) <= 20
    assert np.array_equal(stepped[edges], block[edges])
