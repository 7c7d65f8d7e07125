"""Domain-switching relaxation and creep: a bank of first-order lags on the hysteretic output.

    ẋ_j = (w_j·r - x_j)/τ_j,   q = Σ_j x_j + d,   Σ_j w_j = 1                     (§3.2.2)

r is the relaxing part of the static output (Preisach + the relaxing share of the
anhysteretic part), d the instantaneous share. Because the weights sum to one, a held input
settles exactly on the static (rate-independent) hysteresis: a step ends where a slow ramp
does (§3.2.1, Fig. 3.2). The slow terms, one per decade, give the logarithmic creep law
ΔL(t) ≈ ΔL(0.1 s)[1 + γ·log10(t/0.1 s)] with γ ≈ w_decade / w_fast.

The bank is continuous-time here; ``firmware_sim.physics.lti`` discretises it exactly
together with the mechanics and the sensor.
"""

from __future__ import annotations

import numpy as np

from firmware_sim.params import RelaxationParams
from firmware_sim.physics.lti import StateSpace


def relaxation_system(p: RelaxationParams) -> StateSpace:
    """Inputs (r, d), output q (µm)."""
    tau = np.asarray(p.tau_s, dtype=float)
    w = np.asarray(p.weight, dtype=float)
    n = tau.size
    a = np.diag(-1.0 / tau)
    b = np.zeros((n, 2))
    b[:, 0] = w / tau
    c = np.ones((1, n))
    d = np.array([[0.0, 1.0]])
    return StateSpace(a, b, c, d)


def step_response(p: RelaxationParams, t_s: np.ndarray) -> np.ndarray:
    """Analytic unit-step response of the bank (input r): Σ w_j (1 - exp(-t/τ_j))."""
    t = np.asarray(t_s, dtype=float)[..., None]
    return np.sum(np.asarray(p.weight) * (1.0 - np.exp(-t / np.asarray(p.tau_s))), axis=-1)
