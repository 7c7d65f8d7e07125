"""The design model of eq. 3.3 as a simulated plant: for tests, benchmarks and offline tuning.

    tau ẋh = -xh + b1 [ku u + d(t)],   y = xh + b0 [ku u + d(t)],   b1 = 1 - b0.

The input is a first-order hold between ticks (u ramps from the previous to the new
value, i.e. v = u̇ is piecewise constant, as the ARC's forward-difference integrator
produces it), and xh is integrated exactly for that ramp; with a constant d this is
exactly the model class of Theorem 3.2 (Delta = 0) sampled without error.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class ModelParams:
    b0: float = 0.82
    ku: float = 0.8
    tau_s: float = 2.36e-3
    d0: float = 0.0          # constant part of d (V-equivalent, in µm of g_t units)

    @property
    def theta(self) -> tuple[float, float, float, float]:
        """The true theta of eq. 3.5 for a constant d (so ḋ = 0 and Delta = 0)."""
        b0, ku, tau = self.b0, self.ku, self.tau_s
        return (1.0 / (b0 * ku), 1.0 / (tau * b0 * ku), 1.0 / (tau * b0), self.d0 / (ku * tau * b0))


class ModelPlant:
    """One-input, one-output plant of eq. 3.3 with optional time-varying d and sensor noise."""

    def __init__(self, p: ModelParams = ModelParams(), d_fn: Callable[[float], float] | None = None,
                 noise_um: float = 0.0, seed: int = 0) -> None:
        self.p = p
        self.d_fn = d_fn
        self.noise_um = noise_um
        self._rng = random.Random(seed)
        self.t_s = 0.0
        self.u_v = 0.0
        self.xh = 0.0
        self._dt = -1.0
        self._a = 0.0

    def _d(self, t: float) -> float:
        return self.p.d0 + (self.d_fn(t) if self.d_fn is not None else 0.0)

    def settle(self, u_v: float) -> float:
        """Put the plant at rest under a constant input; returns the true output."""
        self.u_v = u_v
        self.xh = (1.0 - self.p.b0) * (self.p.ku * u_v + self._d(self.t_s))
        return self.true_y

    @property
    def true_y(self) -> float:
        return self.xh + self.p.b0 * (self.p.ku * self.u_v + self._d(self.t_s))

    def step(self, u_next_v: float, dt_s: float) -> float:
        """Ramp u to ``u_next_v`` over dt_s; return the measured y (µm) at the end."""
        p = self.p
        if dt_s != self._dt:
            self._dt = dt_s
            self._a = math.exp(-dt_s / p.tau_s)
        a = self._a
        b1 = 1.0 - p.b0
        m = p.ku * (u_next_v - self.u_v) / dt_s
        c = p.ku * self.u_v + self._d(self.t_s)   # d held over the interval
        self.xh = a * self.xh + b1 * (c * (1.0 - a) + m * (dt_s - p.tau_s * (1.0 - a)))
        self.t_s += dt_s
        self.u_v = u_next_v
        y = self.true_y
        if self.noise_um:
            y += self._rng.gauss(0.0, self.noise_um)
        return y
