"""Each part of the twin on its own: DAC, amplifier, Preisach, relaxation, mechanics, sensor/ADC."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.params import load_twin_params
from firmware_sim.physics.amplifier import Amplifier
from firmware_sim.physics.dac import Dac
from firmware_sim.physics.lti import modal_zoh, zoh
from firmware_sim.physics.mechanics import frequency_response, mechanics_system
from firmware_sim.physics.preisach import Preisach
from firmware_sim.physics.relaxation import relaxation_system, step_response
from firmware_sim.physics.sensor import NOISE_CHUNK, Adc, noise_block, noise_chunk
from firmware_sim.twin import plant_linear_system

P = load_twin_params("p753_e501")


def test_dac_covers_the_amplifier_input_range_at_16_bits() -> None:
    dac = Dac.from_params(P.dac)
    assert dac.volts(0) <= -2.0 and dac.volts(dac.code_max) >= 12.0
    assert dac.lsb_v == pytest.approx(16.0 / 65536)
    for u in (-2.0, 0.0, 1.2345, 10.0):
        assert abs(dac.volts(dac.code(u)) - u) <= dac.lsb_v / 2 + 1e-12
    assert dac.code(-100.0) == 0 and dac.code(100.0) == dac.code_max
    with pytest.raises(ValueError, match="65536"):
        dac.volts(65536)


def test_amplifier_gain_rails_bandwidth_and_slew() -> None:
    dt = 1e-5
    amp = Amplifier(P.amplifier, dt)
    for _ in range(2000):
        v = amp.step(1.0)
    assert v == pytest.approx(10.0)
    for _ in range(2000):
        v = amp.step(13.0)
    assert v == pytest.approx(120.0)  # clamped at the upper rail
    for _ in range(4000):
        v = amp.step(-3.0)
    assert v == pytest.approx(-20.0)
    # small step: first-order response with tau = 1/(2π f)
    amp = Amplifier(P.amplifier, dt)
    tau = 1 / (2 * math.pi * P.amplifier.bandwidth_hz)
    out = [amp.step(0.1) for _ in range(50)]
    t = dt * np.arange(1, 51)
    np.testing.assert_allclose(out, 1.0 * (1 - np.exp(-t / tau)), rtol=1e-9)
    # large step: current limit I/C bounds the slew rate
    amp = Amplifier(P.amplifier, dt)
    out = np.array([amp.step(12.0) for _ in range(200)])
    slew = P.amplifier.current_limit_a / P.amplifier.load_capacitance_f
    assert np.max(np.diff(np.concatenate([[0.0], out]))) <= slew * dt * (1 + 1e-12)
    assert np.max(np.diff(out)) == pytest.approx(slew * dt)


def _preisach(v0: float = 0.0) -> Preisach:
    h = P.hysteresis
    return Preisach(h.term_density_um_per_v2, h.term_skew_per_v, h.term_decay_v, h.term_shoulder, h.v_min, h.v_max, v0)


def _path(op: Preisach, points: list[float], n: int = 200) -> list[float]:
    out = []
    u = op.u
    for p in points:
        for x in np.linspace(u, p, n)[1:]:
            out.append(op.update(float(x)))
        u = p
    return out


def test_preisach_wipes_out_minor_loops() -> None:
    a = _preisach()
    b = _preisach()
    _path(a, [100.0, -20.0])
    _path(b, [100.0, -20.0])
    # a makes a nested minor loop (30 -> 10 -> 25 -> 15) then goes on up; b goes straight up
    _path(a, [30.0, 10.0, 25.0, 15.0])
    assert a.depth == b.depth + 4
    ya = [a.update(v) for v in np.linspace(31.0, 70.0, 50)]
    yb = _path(b, [31.0])[-1:]  # b at 31
    yb += [b.update(v) for v in np.linspace(31.0, 70.0, 50)[1:]]
    np.testing.assert_allclose(ya, yb, atol=1e-12)
    assert a.depth == b.depth  # the minor loops' reversal points were erased


def test_preisach_minor_loops_are_congruent_and_close() -> None:
    a = _preisach()
    b = _preisach()
    _path(a, [100.0, -20.0, 60.0, 10.0])  # two different histories that both
    _path(b, [100.0, 0.0, 85.0, 10.0])    # turn downwards at 10 V
    assert abs(a.y - b.y) > 0.1
    la = _path(a, [40.0, 10.0])
    lb = _path(b, [40.0, 10.0])
    # same input extrema -> same loop shape, only shifted
    np.testing.assert_allclose(np.array(la) - la[-1], np.array(lb) - lb[-1], atol=1e-12)
    # the loop closes: back at its upper reversal point (40 V) the output is where it was
    c = _preisach()
    _path(c, [100.0, -20.0, 40.0])
    y40 = c.y
    _path(c, [10.0, 40.0])
    assert c.y == pytest.approx(y40, abs=1e-12)
    assert max(la) - min(la) > 0.2  # it is a real loop (Preisach part alone)


def test_preisach_is_asymmetric() -> None:
    op = _preisach()
    _path(op, [100.0, -20.0])
    up = np.array(_path(op, [70.0], 901))
    down = np.array(_path(op, [-20.0], 901))[::-1]
    width = down[:-1] - up[:-1]
    u = np.linspace(-20.0, 70.0, 901)[1:]
    # the widest point of the loop is not at its centre: the loop is skewed
    assert abs(u[np.argmax(width)] - 25.0) > 5.0


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-40.0, 140.0), min_size=1, max_size=60))
def test_preisach_output_stays_within_the_outer_loop_and_memory_is_bounded(us: list[float]) -> None:
    op = _preisach()
    top = op.everett(op.v_max, op.v_min)
    for u in us:
        y = op.update(u)
        assert -1e-12 <= y <= top + 1e-12
    # dominant extrema alternate and shrink: depth is bounded by the number of reversals
    assert op.depth <= len(us) + 1
    vs = [v for v, _ in op.stack]
    maxima, minima = vs[0::2], vs[1::2]
    assert all(x >= y for x, y in zip(maxima, maxima[1:]))
    assert all(x <= y for x, y in zip(minima, minima[1:]))


def test_relaxation_bank_discretisation_matches_the_analytic_step() -> None:
    dt = 2e-5
    m = modal_zoh(relaxation_system(P.relaxation), dt)
    x = np.zeros(m.lam.size, dtype=complex)
    out = []
    for _ in range(5000):
        x = m.lam * x + m.gain @ np.array([1.0, 0.0])
        out.append((m.out @ x).real[0])
    t = dt * np.arange(1, 5001)
    np.testing.assert_allclose(out, step_response(P.relaxation, t), atol=1e-12)
    assert sum(P.relaxation.weight) == pytest.approx(1.0)


@pytest.mark.parametrize("fs", [10_000.0, 50_000.0])
def test_modal_zoh_equals_the_matrix_exponential(fs: float) -> None:
    ss = plant_linear_system(P)
    phi, gam = zoh(ss, 1 / fs)
    m = modal_zoh(ss, 1 / fs)
    rng = np.random.default_rng(0)
    u = rng.standard_normal((3000, 2))
    x = np.zeros(phi.shape[0])
    xi = np.zeros(m.lam.size, dtype=complex)
    ref, mod = [], []
    for uk in u:
        x = phi @ x + gam @ uk
        xi = m.lam * xi + m.gain @ uk
        ref.append(ss.c @ x)
        mod.append((m.out @ xi).real)
    np.testing.assert_allclose(np.array(mod), np.array(ref), atol=1e-9)


def test_mechanics_has_two_lightly_damped_modes_and_unit_dc_gain() -> None:
    f = np.linspace(4000, 7000, 3001)
    g = np.abs(frequency_response(P.mechanics, f))
    peaks = [f[i] for i in range(1, f.size - 1) if g[i] > g[i - 1] and g[i] > g[i + 1]]
    assert len(peaks) == 2
    assert abs(frequency_response(P.mechanics, np.array([0.0]))[0] - 1.0) < 1e-12
    ss = mechanics_system(P.mechanics)
    assert np.all(np.linalg.eigvals(ss.a).real < 0)


def test_adc_quantises_and_flags_saturation() -> None:
    adc = Adc.from_params(P.adc)
    assert (adc.code_min, adc.code_max) == (-32768, 32767)
    assert adc.convert(0.0) == (0, False)
    assert adc.convert(10.5) == (32767, True)
    assert adc.convert(-10.5) == (-32768, True)
    c, sat = adc.convert(1.0)
    assert not sat and abs(adc.volts(c) - 1.0) <= adc.lsb_v / 2
    codes, sats = adc.convert_block(np.array([0.0, 1.0, 10.5, -10.5]))
    assert codes.tolist() == [0, c, 32767, -32768] and sats.tolist() == [False, False, True, True]


def test_noise_is_indexed_by_sample_number() -> None:
    a = noise_block(3, NOISE_CHUNK - 10, 20, 1.0)
    c0, c1 = noise_chunk(3, 0, 1.0), noise_chunk(3, 1, 1.0)
    np.testing.assert_array_equal(a, np.concatenate([c0[-10:], c1[:10]]))
    assert not np.array_equal(noise_chunk(4, 0, 1.0), c0)
    assert np.std(c0) == pytest.approx(1.0, rel=0.02)


def test_preisach_block_update_matches_sample_by_sample() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(100_000) / 10_000
    u = (40 * np.sin(2 * np.pi * 0.3 * t) * np.exp(-t / 5) + 30 + 10 * np.sin(2 * np.pi * 2.1 * t)
         + np.repeat(rng.standard_normal(1000), 100))
    a, b = _preisach(), _preisach()
    ya = np.array([a.update(float(x)) for x in u])
    yb = b.update_block(u)
    np.testing.assert_allclose(yb, ya, atol=1e-12)
    assert len(a.stack) == len(b.stack) and a.ascending == b.ascending
    np.testing.assert_allclose([v for v, _ in a.stack], [v for v, _ in b.stack], atol=0)
    # noisy input (short runs) takes the scalar path and agrees as well
    w = 30 + rng.standard_normal(2000)
    np.testing.assert_allclose(b.update_block(w), [a.update(float(x)) for x in w], atol=1e-12)


def test_amplifier_block_matches_steps_with_and_without_current_limit() -> None:
    dt = 1e-4
    for u in (np.linspace(0.0, 2.0, 5000), np.concatenate([np.zeros(10), np.full(100, 12.0)])):
        a, b = Amplifier(P.amplifier, dt), Amplifier(P.amplifier, dt)
        np.testing.assert_array_equal(b.step_block(u), [a.step(float(x)) for x in u])  # same arithmetic
        assert a.v == b.v


def test_modes_above_nyquist_are_sampled_exactly() -> None:
    """At 10 kHz the 5.1/5.8 kHz modes lie above Nyquist; the samples still equal the
    continuous step response at the sample instants (exact ZOH, no sub-stepping needed)."""
    fs = 10_000.0
    m = modal_zoh(mechanics_system(P.mechanics), 1 / fs)
    x = np.zeros(m.lam.size, dtype=complex)
    got = []
    for _ in range(200):
        x = m.lam * x + m.gain[:, 0]
        got.append((m.out[0] @ x).real)
    t = np.arange(1, 201) / fs
    want = np.zeros_like(t)
    for f, z, r in zip(P.mechanics.mode_hz, P.mechanics.damping, P.mechanics.residue):
        w = 2 * np.pi * f
        wd = w * np.sqrt(1 - z * z)
        want += r * (1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / np.sqrt(1 - z * z) * np.sin(wd * t)))
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_preisach_everett_is_the_integral_of_its_density() -> None:
    """E(α, β) in closed form equals ∫∫ μ over the triangle β <= β' <= α' <= α (both terms kinds:
    a ridge with a shoulder ρ > 0 and a pure exponential), and descending branches use it too."""
    from scipy.integrate import dblquad

    c, kap, lam, rho = [0.003, 0.001], [-0.005, 0.01], [40.0, 15.0], [1.2, 0.0]
    op = Preisach(c, kap, lam, rho, -30.0, 130.0, 0.0)

    def mu(a: float, b: float) -> float:
        return sum(ci * math.exp(ki * (a + b)) * (1 + ri * (a - b) / li) * math.exp(-(a - b) / li)
                   for ci, ki, li, ri in zip(c, kap, lam, rho))

    for alpha, beta in [(10.0, -5.0), (100.0, -20.0), (120.0, 110.0), (3.0, 2.999)]:
        num = dblquad(lambda b, a: mu(a, b), beta, alpha, lambda a: beta, lambda a: a, epsabs=1e-15)[0]
        assert op.everett(alpha, beta) == pytest.approx(num, rel=1e-9)
    down = Preisach(c, kap, lam, rho, -30.0, 130.0, 0.0)
    down.update(100.0)
    y_top = down.y
    down.update(20.0)  # first-order descent from 100 V: the drop is E(100, 20)
    assert y_top - down.y == pytest.approx(op.everett(100.0, 20.0), rel=1e-12)
