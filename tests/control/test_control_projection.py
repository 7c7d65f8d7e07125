"""Discontinuous projection (eq. 3.9) and its properties P1 and P2 (eq. 3.10)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_hil.control.projection import proj, proj_vec, project_step

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


@st.composite
def bounded_case(draw: st.DrawFn) -> tuple[list[float], list[float], list[float], list[float], list[float]]:
    n = draw(st.integers(1, 10))
    lo = [draw(st.floats(-1e3, 1e3)) for _ in range(n)]
    hi = [a + draw(st.floats(1e-3, 1e3)) for a in lo]
    # the true theta strictly inside, the estimate anywhere in the closed set (often on a bound)
    theta = [a + draw(st.floats(0.01, 0.99)) * (b - a) for a, b in zip(lo, hi)]
    where = st.sampled_from(["lo", "hi", "in"])
    th_hat = []
    for a, b in zip(lo, hi):
        w = draw(where)
        th_hat.append(a if w == "lo" else b if w == "hi" else a + draw(st.floats(0, 1)) * (b - a))
    gamma = [draw(st.floats(1e-3, 1e6)) for _ in range(n)]
    return lo, hi, theta, th_hat, gamma


@given(bounded_case(), st.lists(finite, min_size=10, max_size=10))
def test_p2_projection_never_adds_to_the_lyapunov_derivative(case, xs) -> None:  # type: ignore[no-untyped-def]
    lo, hi, theta, th_hat, gamma = case
    x = xs[: len(lo)]
    g_x = [g * xi for g, xi in zip(gamma, x)]
    p = proj_vec(th_hat, g_x, lo, hi)
    # P2: theta_tildeᵀ (Γ⁻¹ Proj(Γ x) - x) <= 0, with theta_tilde = theta_hat - theta
    val = sum((th - t) * (pi / g - xi) for th, t, pi, g, xi in zip(th_hat, theta, p, gamma, x))
    assert val <= 1e-9 * (1.0 + sum(abs(xi) for xi in x) * max(hi[i] - lo[i] for i in range(len(lo))))


@given(bounded_case(), st.lists(st.lists(finite, min_size=10, max_size=10), min_size=1, max_size=50),
       st.floats(1e-6, 1e-1))
@settings(max_examples=200)
def test_p1_estimates_stay_in_the_closed_set(case, rates, dt) -> None:  # type: ignore[no-untyped-def]
    lo, hi, _, th_hat, _ = case
    th = list(th_hat)
    for r in rates:
        project_step(th, r[: len(th)], lo, hi, dt)
        assert all(a <= t <= b for a, t, b in zip(lo, th, hi))


def test_projection_cuts_only_the_outward_component() -> None:
    assert proj(1.0, 5.0, 0.0, 1.0) == 0.0          # at the top, pushing up: stopped
    assert proj(1.0, -5.0, 0.0, 1.0) == -5.0        # at the top, pulling down: passes
    assert proj(0.0, -5.0, 0.0, 1.0) == 0.0         # at the bottom, pushing down: stopped
    assert proj(0.0, 5.0, 0.0, 1.0) == 5.0
    assert proj(0.5, 5.0, 0.0, 1.0) == 5.0          # inside: identity
    th = [0.9]
    project_step(th, [10.0], [0.0], [1.0], 1.0)     # a step that would overshoot is clamped
    assert th == [1.0]
