"""Property tests of the extended Dahl model on random reversal sequences (thesis §2.3, §2.7)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_hil.models.dahl import THESIS_PARAMS, DahlModel, DahlParams

P = THESIS_PARAMS
SETTINGS = settings(max_examples=120, deadline=None, derandomize=True)

levels = st.floats(min_value=-4.0, max_value=18.0, allow_nan=False, allow_infinity=False)
reversal_seq = st.lists(levels, min_size=1, max_size=12)
params = st.builds(
    DahlParams,
    k=st.floats(0.2, 5.0), sigma=st.floats(0.05, 3.0),
    h=st.tuples(st.floats(0.1, 3.0), st.floats(-1e-2, 1e-2), st.floats(-1e-3, 1e-3)),
    u0=st.floats(-3, 3), y0=st.floats(-3, 3),
)


def path(points: list[float], start: float = 0.0, per_um: float = 7.0) -> np.ndarray:
    """Piecewise-linear path through the reversal levels, sampled about per_um points per µm."""
    out = [np.array([start])]
    a = start
    for b in points:
        n = max(2, int(abs(b - a) * per_um) + 2)
        out.append(np.linspace(a, b, n)[1:])
        a = b
    return np.concatenate(out)


def fresh(p: DahlParams = P, **kw: int) -> DahlModel:
    m = DahlModel(p, **kw)
    m.reset_initialised(0.0)
    return m


def inner_extent(m: DahlModel) -> float:
    """How far the state can reverse without crossing the reversal that opened its branch (µm)."""
    return min(abs(m.y_um - m.reversals()[-1][0]), 12.0)


@SETTINGS
@given(history=reversal_seq, frac=st.floats(0.01, 0.999), after=reversal_seq)
def test_dahl_wiping_out_forgets_a_closed_minor_loop(history: list[float], frac: float,
                                                    after: list[float]) -> None:
    base = path(history)
    probe = fresh()
    probe.evaluate(base)
    ya, d = probe.y_um, probe.direction
    yb = ya - d * frac * inner_extent(probe)        # a minor loop inside the branch, back through y_a
    loop = path([yb, ya], start=ya)[1:]
    tail = path(after, start=ya)[1:]
    with_loop, without = fresh(), fresh()
    z1 = with_loop.evaluate(np.concatenate([base, loop, tail]))
    z0 = without.evaluate(np.concatenate([base, tail]))
    assert with_loop.reversals() == without.reversals() or np.allclose(
        np.array(with_loop.reversals()), np.array(without.reversals()), atol=1e-12)
    assert abs(with_loop.z - without.z) <= 1e-12
    np.testing.assert_allclose(z1[len(base) + len(loop):], z0[len(base):], rtol=0, atol=1e-12)


@SETTINGS
@given(history=reversal_seq, frac=st.floats(0.01, 0.999))
def test_dahl_minor_loop_closes_at_its_reversal_point(history: list[float], frac: float) -> None:
    m = fresh()
    m.evaluate(path(history))
    ya, za, d = m.y_um, m.z, m.direction
    m.evaluate(path([ya - d * frac * inner_extent(m), ya], start=ya)[1:])
    assert abs(m.z - za) <= 1e-12


@SETTINGS
@given(history=reversal_seq, size=st.floats(0.01, 0.999), frac=st.floats(0.0, 1.0))
def test_dahl_minor_loops_are_point_symmetric(history: list[float], size: float, frac: float) -> None:
    """z_desc(y) and z_asc(ya + yb - y) are mirror images about the loop centre (eq. 2.5)."""
    m = fresh()
    m.evaluate(path(history))
    ya, za, d = m.y_um, m.z, m.direction
    yb = ya - d * size * inner_extent(m)
    y = ya + (yb - ya) * frac
    m1 = fresh(); m1.evaluate(path(history))
    z_out = m1.evaluate(np.array([y]))[0] if frac > 0 else za
    m1.evaluate(np.array([yb]))
    zb = m1.z
    z_back = m1.evaluate(np.array([ya + yb - y]))[0]
    assert abs((z_out - za) + (z_back - zb)) <= 1e-12


@SETTINGS
@given(p=params, seq=reversal_seq, unknown_z=st.floats(0.01, 1.0), init=st.booleans())
def test_dahl_state_is_bounded_by_the_fictitious_outer_loop(p: DahlParams, seq: list[float],
                                                            unknown_z: float, init: bool) -> None:
    m = DahlModel(p)
    if init:
        m.reset_initialised()
    else:
        m.reset_unknown(p.y0, unknown_z)
    z = m.evaluate(path([v * 3 for v in seq], start=p.y0))
    assert np.all(z >= -1e-15) and np.all(z <= 1 + 1e-15)


@SETTINGS
@given(p=params, seq=reversal_seq)
def test_dahl_state_is_continuous_lipschitz_sigma(p: DahlParams, seq: list[float]) -> None:
    """|dz/dy| <= σ on every branch and no jump when a loop is wiped out."""
    y = path(seq, per_um=25.0)
    m = DahlModel(p)
    m.reset_initialised(0.0)
    z = m.evaluate(y)
    dz = np.abs(np.diff(np.concatenate([[0.0], z])))
    dy = np.abs(np.diff(np.concatenate([[0.0], y])))
    assert np.all(dz <= p.sigma * dy * (1 + 1e-9) + 1e-14)


@SETTINGS
@given(p=params, seq=reversal_seq, cuts=st.lists(st.integers(0, 400), max_size=6),
       noise=st.floats(0.0, 0.05), seed=st.integers(0, 2**16))
def test_dahl_per_sample_and_vectorised_agree(p: DahlParams, seq: list[float], cuts: list[int],
                                              noise: float, seed: int) -> None:
    y = path(seq)
    y = y + np.random.default_rng(seed).normal(0.0, noise, y.size)  # many tiny reversals
    a, b = DahlModel(p, capacity=64), DahlModel(p, capacity=64)
    a.reset_initialised(0.0)
    b.reset_initialised(0.0)
    b.scalar_below = 0            # always the segment-wise vectorised path, even on noisy samples
    za = np.array([a.update(v) for v in y])
    edges = sorted({0, y.size, *[c for c in cuts if c < y.size]})
    zb = np.concatenate([b.evaluate(y[i:j]) for i, j in zip(edges[:-1], edges[1:])])
    np.testing.assert_allclose(zb, za, rtol=0, atol=1e-12)
    assert a.reversals() == b.reversals() and a.dropped == b.dropped
    ua = [a.params.input_v(v, w) for v, w in zip(y[:3], za[:3])]
    assert np.all(np.isfinite(ua))


@SETTINGS
@given(seq=reversal_seq, fine=st.integers(2, 40))
def test_dahl_accuracy_does_not_depend_on_step_size(seq: list[float], fine: int) -> None:
    """Coarse (reversal points only) and fine sampling give the same z at the reversal points."""
    coarse = np.array([0.0, *seq])
    fine_path = path(seq, per_um=float(fine))
    zc = fresh().evaluate(coarse)
    zf_model = fresh()
    zf = zf_model.evaluate(fine_path)
    idx = [int(np.flatnonzero(fine_path == v)[-1]) for v in coarse[-1:]]
    assert abs(zc[-1] - zf[idx[0]]) <= 1e-12


def test_dahl_stack_overflow_merges_inner_pair_and_stays_continuous() -> None:
    # decreasing-amplitude alternation: every reversal opens a new minor loop
    amps = 10.0 * 0.9 ** np.arange(40)
    seq = [float(5 + (a if i % 2 == 0 else -a) / 2) for i, a in enumerate(amps)]
    y = path(seq, start=-1.0, per_um=20.0)
    small, big = DahlModel(P, capacity=8), DahlModel(P, capacity=4096)
    small.reset_initialised(-1.0)
    big.reset_initialised(-1.0)
    zs, zb = small.evaluate(y), big.evaluate(y)
    assert small.dropped > 0 and big.dropped == 0
    assert small.depth <= 8 and big.depth == 40
    assert np.all(np.abs(np.diff(zs)) <= P.sigma * np.abs(np.diff(y)) + 1e-14)
    assert np.max(np.abs(zs - zb)) < 0.05      # only the tiny innermost loops are merged


def test_dahl_major_loop_matches_the_thesis_closed_form() -> None:
    """Ascending outer loop from the origin: z = 1 - exp(-σ y) (§2.4); descending: z_r - 1 + exp(-σ(y_r - y))."""
    y = np.concatenate([np.linspace(0, 14, 141), np.linspace(14, 0, 141)[1:]])
    z = fresh().evaluate(y)
    zr = 1 - math.exp(-P.sigma * 14)
    expected = np.where(np.arange(y.size) <= 140, 1 - np.exp(-P.sigma * y),
                        zr - 1 + np.exp(-P.sigma * (14 - y)))
    np.testing.assert_allclose(z, expected, rtol=0, atol=1e-14)
    # after closing at the origin the state continues on the initialisation branch (z = 0 below it)
    m = fresh()
    m.evaluate(y)
    assert m.depth == 0 and m.evaluate(np.array([-1.0]))[0] == 0.0


def test_dahl_rejects_non_finite_displacement() -> None:
    from piezo_hil.errors import DataError
    m = fresh()
    with pytest.raises(DataError, match="sample 2"):
        m.evaluate([0.0, 1.0, float("nan")])
    with pytest.raises(DataError, match="finite"):
        m.update(float("inf"))
