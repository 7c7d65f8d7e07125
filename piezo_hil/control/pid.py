"""Baselines: PI/PID with notch filters, as on PI's digital controllers, and a plain P.

PID (error e = y_d - y, so gains are positive):

    u = u0 + kp e + ki ∫e dt + kd ė_f,      ė_f: derivative through a first-order low-pass,

then through up to a few notch filters (biquads, bilinear transform with pre-warping,
like the two notch filters of an E-727) and clamped to [u_min_v, u_max_v]. Anti-windup
is conditional integration: while the output is clamped and the error pushes further
into the limit, the integral holds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from piezo_hil.errors import ConfigError


@dataclass(frozen=True)
class Notch:
    """A notch at ``freq_hz``, -3 dB width ``width_hz``; ``depth`` = gain at the centre (0: full)."""

    freq_hz: float
    width_hz: float
    depth: float = 0.0

    def __post_init__(self) -> None:
        if not self.freq_hz > 0.0 or not self.width_hz > 0.0:
            raise ConfigError(f"notch: freq_hz={self.freq_hz} and width_hz={self.width_hz} must be > 0")
        if not 0.0 <= self.depth < 1.0:
            raise ConfigError(f"notch: depth={self.depth} must be in [0, 1)")

    def coefficients(self, dt_s: float) -> tuple[float, float, float, float, float]:
        """(b0, b1, b2, a1, a2) of the discrete biquad, a0 normalised to 1."""
        fs = 1.0 / dt_s
        if self.freq_hz >= 0.5 * fs:
            raise ConfigError(f"notch at {self.freq_hz} Hz is above the Nyquist frequency {0.5 * fs} Hz")
        w0 = 2.0 * math.pi * self.freq_hz
        wp = 2.0 * fs * math.tan(w0 / (2.0 * fs))           # pre-warped centre
        zp = self.width_hz / (2.0 * self.freq_hz)            # pole damping from the width
        zz = self.depth * zp                                  # zero damping: depth at the centre
        c = 2.0 * fs
        # H(s) = (s² + 2 zz wp s + wp²) / (s² + 2 zp wp s + wp²), s = c (z-1)/(z+1)
        n0 = c * c + 2 * zz * wp * c + wp * wp
        n1 = 2 * (wp * wp - c * c)
        n2 = c * c - 2 * zz * wp * c + wp * wp
        d0 = c * c + 2 * zp * wp * c + wp * wp
        d1 = 2 * (wp * wp - c * c)
        d2 = c * c - 2 * zp * wp * c + wp * wp
        return (n0 / d0, n1 / d0, n2 / d0, d1 / d0, d2 / d0)


@dataclass(frozen=True)
class PIDConfig:
    """Gains in V/µm (kp), V/(µm·s) (ki), V·s/µm (kd); derivative low-pass in Hz."""

    kp: float = 0.5
    ki: float = 10000.0
    kd: float = 0.0
    d_cutoff_hz: float = 2000.0
    notches: tuple[Notch, ...] = (Notch(5600.0, 2000.0),)
    u_min_v: float = -2.0
    u_max_v: float = 10.0

    def __post_init__(self) -> None:
        for n in ("kp", "ki", "kd"):
            if not getattr(self, n) >= 0.0:
                raise ConfigError(f"PID config: {n}={getattr(self, n)} must be >= 0")
        if not self.d_cutoff_hz > 0.0:
            raise ConfigError(f"PID config: d_cutoff_hz={self.d_cutoff_hz} must be > 0")
        if not self.u_min_v < self.u_max_v:
            raise ConfigError(f"PID config: u_min_v={self.u_min_v} must be below u_max_v={self.u_max_v}")


class PID:
    """PI/PID with notch filters (baseline)."""

    term_names: tuple[str, ...] = ("e", "up", "ui", "ud", "u_pid", "u", "sat")
    theta_names: tuple[str, ...] = ()

    def __init__(self, cfg: PIDConfig = PIDConfig()) -> None:
        self.cfg = cfg
        self._dt = -1.0
        self._coef: list[tuple[float, float, float, float, float]] = []
        self._z: list[list[float]] = [[0.0, 0.0] for _ in cfg.notches]
        self._i = 0.0
        self._u0 = 0.0
        self._ef = 0.0
        self._eprev = 0.0
        self._first = True
        self._last: tuple[float, ...] = (0.0,) * 7

    def reset(self, y0_um: float, u0_v: float) -> None:
        """Start bumpless from the input now applied."""
        self._u0 = float(u0_v)
        self._i = 0.0
        self._ef = 0.0
        self._first = True
        self._last = (0.0, 0.0, 0.0, 0.0, 0.0, self._u0, 0.0)
        # notch states initialised at steady state for the input u0 (unit DC gain)
        self._z = [[None, None] for _ in self.cfg.notches]  # type: ignore[list-item]

    def _setup(self, dt: float) -> None:
        self._coef = [n.coefficients(dt) for n in self.cfg.notches]
        self._dt = dt
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * self.cfg.d_cutoff_hz * dt)

    def step(self, y_um: float, ref: Sequence[float], dt_s: float) -> float:
        if dt_s != self._dt:
            self._setup(dt_s)
        cfg = self.cfg
        e = ref[0] - y_um
        if self._first:
            self._eprev = e
            self._first = False
        # filtered derivative
        self._ef += self._alpha * ((e - self._eprev) / dt_s - self._ef)
        self._eprev = e
        up = cfg.kp * e
        ud = cfg.kd * self._ef
        i_new = self._i + cfg.ki * e * dt_s
        x = self._u0 + up + i_new + ud
        # notch filters (transposed direct form II)
        for j, (b0, b1, b2, a1, a2) in enumerate(self._coef):
            z = self._z[j]
            if z[0] is None:                    # steady state for constant input x
                z[0] = x * (1.0 - b0)
                z[1] = x * (b2 - a2)
            yv = b0 * x + z[0]
            z[0] = b1 * x - a1 * yv + z[1]
            z[1] = b2 * x - a2 * yv
            x = yv
        u = x
        sat = 0.0
        if u > cfg.u_max_v:
            u, sat = cfg.u_max_v, 1.0
        elif u < cfg.u_min_v:
            u, sat = cfg.u_min_v, -1.0
        if not ((sat > 0.0 and e > 0.0) or (sat < 0.0 and e < 0.0)):
            self._i = i_new                     # conditional integration (anti-windup)
        self._last = (e, up, self._i, ud, self._u0 + up + self._i + ud, u, sat)
        return u

    @property
    def terms(self) -> dict[str, float]:
        return dict(zip(self.term_names, self._last))

    def term_values(self) -> tuple[float, ...]:
        return self._last

    @property
    def theta(self) -> tuple[float, ...]:
        return ()


class PController:
    """u = u0 + kp (y_d - y), clamped: the trivial baseline for cost comparisons."""

    term_names: tuple[str, ...] = ("e", "u")
    theta_names: tuple[str, ...] = ()

    def __init__(self, kp: float = 0.5, u_min_v: float = -2.0, u_max_v: float = 10.0) -> None:
        self.kp = kp
        self.u_min_v = u_min_v
        self.u_max_v = u_max_v
        self._u0 = 0.0
        self._last = (0.0, 0.0)

    def reset(self, y0_um: float, u0_v: float) -> None:
        self._u0 = float(u0_v)

    def step(self, y_um: float, ref: Sequence[float], dt_s: float) -> float:
        e = ref[0] - y_um
        u = self._u0 + self.kp * e
        if u > self.u_max_v:
            u = self.u_max_v
        elif u < self.u_min_v:
            u = self.u_min_v
        self._last = (e, u)
        return u

    @property
    def terms(self) -> dict[str, float]:
        return dict(zip(self.term_names, self._last))

    @property
    def theta(self) -> tuple[float, ...]:
        return ()
