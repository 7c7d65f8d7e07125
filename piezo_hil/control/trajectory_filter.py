"""Trajectory filter of eq. 3.24 (§3.4.2), discretised exactly.

    ÿd + 2ζωn ẏd + ωn² yd = ÿr + 2ζωn ẏr + ωn² yr,    yd(0) = x1(0), ẏd(0) = ẋ1(0).

With numerator equal to denominator the filter passes a smooth reference through
unchanged; what it adds is the decay of the initial mismatch. In error coordinates
ε = yd - yr the equation is homogeneous, ε̈ + 2ζωn ε̇ + ωn² ε = 0, so the exact
discrete update is ε[k+1] = Φ ε[k] with Φ = expm(A dt) - no discretisation error
whatever dt (the matrix exponential is computed in closed form, and cached per dt).

The desired state at sample k is (yr + ε, ẏr + ε̇, ÿr + ε̈) with ε̈ = -2ζωn ε̇ - ωn² ε.
A reference with jumps (a square wave) should be given as its second-order-shaped
version (``trajectories.Square`` does this), since eq. 3.24 passes jumps through.
"""

from __future__ import annotations

import math

from piezo_hil.control.arc import Ref
from piezo_hil.errors import ConfigError


def _expm2(zeta: float, wn: float, dt: float) -> tuple[float, float, float, float]:
    """exp(A dt) for A = [[0, 1], [-wn², -2 zeta wn]] in closed form."""
    a = zeta * wn
    if abs(zeta - 1.0) < 1e-9:                 # critically damped: repeated root -wn
        ex = math.exp(-wn * dt)
        return ((1.0 + wn * dt) * ex, dt * ex, -wn * wn * dt * ex, (1.0 - wn * dt) * ex)
    if zeta < 1.0:                             # underdamped
        wd = wn * math.sqrt(1.0 - zeta * zeta)
        ex = math.exp(-a * dt)
        c, s = math.cos(wd * dt), math.sin(wd * dt)
        return (ex * (c + a / wd * s), ex * s / wd, -ex * wn * wn / wd * s, ex * (c - a / wd * s))
    r = wn * math.sqrt(zeta * zeta - 1.0)      # overdamped: roots -a ± r
    ex = math.exp(-a * dt)
    ch, sh = math.cosh(r * dt), math.sinh(r * dt)
    return (ex * (ch + a / r * sh), ex * sh / r, -ex * wn * wn / r * sh, ex * (ch - a / r * sh))


class TrajectoryFilter:
    """Second-order filter of eq. 3.24; default ζ = 1, ωn = 2π·100 rad/s."""

    def __init__(self, zeta: float = 1.0, wn_rad_s: float = 2.0 * math.pi * 100.0) -> None:
        if not zeta > 0.0:
            raise ConfigError(f"TrajectoryFilter: zeta={zeta} must be > 0")
        if not wn_rad_s > 0.0:
            raise ConfigError(f"TrajectoryFilter: wn_rad_s={wn_rad_s} must be > 0")
        self.zeta = float(zeta)
        self.wn = float(wn_rad_s)
        self._e = 0.0
        self._ed = 0.0
        self._dt = -1.0
        self._phi = (1.0, 0.0, 0.0, 1.0)
        self._started = False

    def reset(self, y0_um: float, y0_dot_um_s: float, yr_um: float, yr_dot_um_s: float) -> None:
        """Initialise at the stage's position and velocity against the reference at t = 0."""
        self._e = float(y0_um) - float(yr_um)
        self._ed = float(y0_dot_um_s) - float(yr_dot_um_s)
        self._started = False

    def step(self, yr: float, yr_dot: float, yr_ddot: float, dt_s: float) -> Ref:
        """Desired state at this sample. The first call returns the initial state; each
        later call advances ε by dt_s (exactly) and adds the reference at the new sample."""
        if self._started:
            if dt_s != self._dt:
                self._phi = _expm2(self.zeta, self.wn, dt_s)
                self._dt = dt_s
            p00, p01, p10, p11 = self._phi
            e, ed = self._e, self._ed
            self._e = p00 * e + p01 * ed
            self._ed = p10 * e + p11 * ed
        else:
            self._started = True
        e, ed = self._e, self._ed
        edd = -2.0 * self.zeta * self.wn * ed - self.wn * self.wn * e
        return Ref(yr + e, yr_dot + ed, yr_ddot + edd)

    @property
    def mismatch_um(self) -> float:
        """ε = yd - yr at the last sample."""
        return self._e
