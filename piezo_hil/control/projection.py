"""Discontinuous projection for parameter adaptation (thesis eq. 3.9, properties eq. 3.10).

The projection stops the component ``i`` of an update from pushing the estimate
``theta_hat[i]`` past its bound:

    Proj_i(x_i) = 0    if theta_hat_i >= theta_max_i and x_i > 0,
                       or theta_hat_i <= theta_min_i and x_i < 0      (eq. 3.9)
                = x_i  otherwise.

In discrete time (forward difference, as on the thesis's dSPACE board) a step
``theta_hat + dt * Proj(Gamma phi e)`` can still overshoot a bound by at most one
step; :func:`project_step` clamps it back, which keeps P1 (the estimate stays in
the closed set [theta_min, theta_max]) exactly at every sample.

Everything here is plain scalar Python over short lists: these functions run at
50 kHz inside ``step()``.
"""

from __future__ import annotations

from collections.abc import Sequence


def proj(theta_hat_i: float, x_i: float, lo_i: float, hi_i: float) -> float:
    """One component of the discontinuous projection (eq. 3.9)."""
    if x_i > 0.0 and theta_hat_i >= hi_i:
        return 0.0
    if x_i < 0.0 and theta_hat_i <= lo_i:
        return 0.0
    return x_i


def proj_vec(theta_hat: Sequence[float], x: Sequence[float],
             lo: Sequence[float], hi: Sequence[float]) -> list[float]:
    """Component-wise projection of a whole update vector (eq. 3.9)."""
    return [proj(t, xi, a, b) for t, xi, a, b in zip(theta_hat, x, lo, hi)]


def project_step(theta_hat: list[float], rate: Sequence[float],
                 lo: Sequence[float], hi: Sequence[float], dt_s: float) -> None:
    """In-place forward-difference update ``theta_hat += dt * Proj(rate)``, clamped to bounds.

    ``rate`` is the unprojected adaptation rate (for eq. 3.15, ``Gamma phi e``).
    """
    for i in range(len(theta_hat)):
        t = theta_hat[i]
        r = rate[i]
        if r > 0.0:
            if t < hi[i]:
                t += r * dt_s
                if t > hi[i]:
                    t = hi[i]
                theta_hat[i] = t
        elif r < 0.0:
            if t > lo[i]:
                t += r * dt_s
                if t < lo[i]:
                    t = lo[i]
                theta_hat[i] = t
