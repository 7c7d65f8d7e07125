"""Baseline: hysteresis-inverse feedforward + sliding-mode feedback (after Bashash & Jalili 2007).

Bashash and Jalili place a hysteresis inverse between a sliding-mode controller and
the stage, and design the sliding mode around a nominal linear model. Here the
nominal model is the static gain g (µm/V) that is left once the inverse has removed
the hysteresis, and the feedback is an integral sliding mode with a boundary layer:

    e = y - y_d,   s = e + λ ∫e dt,
    u = u_ff(y_d) + w,   ẇ = -(1/g) [λ e + κ s + η sat(s/φ)]

so that, on the nominal model, ṡ = -κ s - η sat(s/φ) (reaching law) and on the
sliding surface ė = -λ e. u_ff is the hysteresis inverse stepped along y_d (any
object with ``step(y_um) -> u_v``, e.g. the extended Dahl model); without one, the
linear inverse y_d/g is used. Anti-windup: w and ∫e hold while u is clamped and the
feedback pushes further into the limit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from piezo_hil.control.arc import HysteresisFeedforward
from piezo_hil.errors import ConfigError


@dataclass(frozen=True)
class SMCConfig:
    """g in µm/V; λ, κ in 1/s; η in µm/s; φ (boundary layer) in µm."""

    g_um_per_v: float = 1.0
    lam: float = 2.0 * math.pi * 150.0
    kappa: float = 2.0 * math.pi * 300.0
    eta: float = 50.0
    phi_um: float = 0.01
    u_min_v: float = -2.0
    u_max_v: float = 10.0

    def __post_init__(self) -> None:
        for n in ("g_um_per_v", "lam", "phi_um"):
            if not getattr(self, n) > 0.0:
                raise ConfigError(f"SMC config: {n}={getattr(self, n)} must be > 0")
        for n in ("kappa", "eta"):
            if not getattr(self, n) >= 0.0:
                raise ConfigError(f"SMC config: {n}={getattr(self, n)} must be >= 0")
        if not self.u_min_v < self.u_max_v:
            raise ConfigError(f"SMC config: u_min_v={self.u_min_v} must be below u_max_v={self.u_max_v}")


class SlidingModeFF:
    """Hysteresis-inverse feedforward with integral sliding-mode feedback (baseline)."""

    term_names: tuple[str, ...] = ("e", "s", "u_ff", "w", "u", "sat")
    theta_names: tuple[str, ...] = ()

    def __init__(self, cfg: SMCConfig = SMCConfig(),
                 feedforward: HysteresisFeedforward | None = None) -> None:
        self.cfg = cfg
        self.feedforward = feedforward
        self._inv_g = 1.0 / cfg.g_um_per_v
        self._w = 0.0
        self._ie = 0.0
        self._last: tuple[float, ...] = (0.0,) * 6

    def _uff(self, yd: float) -> float:
        ff = self.feedforward
        return ff.step(yd) if ff is not None else yd * self._inv_g

    def reset(self, y0_um: float, u0_v: float) -> None:
        """Bumpless: w starts at the difference between the input now applied and u_ff(y0)."""
        self._w = float(u0_v) - self._uff(y0_um)
        self._ie = 0.0
        self._last = (0.0, 0.0, float(u0_v) - self._w, self._w, float(u0_v), 0.0)

    def step(self, y_um: float, ref: Sequence[float], dt_s: float) -> float:
        c = self.cfg
        yd = ref[0]
        e = y_um - yd
        s = e + c.lam * self._ie
        r = s / c.phi_um
        sat_s = 1.0 if r > 1.0 else (-1.0 if r < -1.0 else r)
        wdot = -self._inv_g * (c.lam * e + c.kappa * s + c.eta * sat_s)
        w_new = self._w + wdot * dt_s
        uff = self._uff(yd)
        u = uff + w_new
        sat = 0.0
        if u > c.u_max_v:
            u, sat = c.u_max_v, 1.0
        elif u < c.u_min_v:
            u, sat = c.u_min_v, -1.0
        if not ((sat > 0.0 and wdot > 0.0) or (sat < 0.0 and wdot < 0.0)):
            self._w = w_new
            self._ie += e * dt_s
        else:
            self._w = u - uff
        self._last = (e, s, uff, self._w, u, sat)
        return u

    @property
    def terms(self) -> dict[str, float]:
        return dict(zip(self.term_names, self._last))

    def term_values(self) -> tuple[float, ...]:
        return self._last

    @property
    def theta(self) -> tuple[float, ...]:
        return ()
