"""Reference trajectories with analytic derivatives, and the check that refuses unsafe ones.

Every trajectory gives y (µm), ẏ (µm/s), ÿ (µm/s²) at any array of times (s) through
``evaluate(t)``; ``period_s`` is its period (None if it has none). Procedures evaluate
the whole reference before anything moves, validate it with :func:`check_trajectory`,
and step through the arrays in the control loop.

- :class:`Sine`: y = base + span/2 (1 - cos 2πft), the form of Table 3.1 / §4.5.2 (starts at rest).
- :func:`table_3_2`: the six profiles of Table 3.2 (:class:`MultiCosine`).
- :class:`PseudoTriangle`: §4.5.2 - constant velocity for a fraction of the period (0.8),
  turnarounds at constant acceleration.
- :class:`Hold`: a constant set point (the closed-loop noise floor's "nothing to track").
- :class:`Square` / :class:`Steps`: set-points whose jumps are shaped by the critically
  damped second-order response of eq. 3.24 (ζ = 1, ωn = 2π·100 rad/s by default), so
  that ẏ and ÿ exist; this is the "response of a second order transfer function" the
  stage follows in fig. 3.9-3.10.
- :class:`FromSamples` / :func:`from_file`: arbitrary samples, differentiated through a
  cubic smoothing spline whose smoothing is chosen by generalised cross-validation
  (scipy's ``make_smoothing_spline``). Chosen over Savitzky-Golay because it needs
  neither evenly spaced samples nor a hand-picked window, and its derivatives are those
  of one C² function, consistent with each other.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from fractions import Fraction
from functools import reduce
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from piezo_hil.errors import ConfigError, DataError, TrajectoryError

Arr = NDArray[np.float64]
TWO_PI = 2.0 * math.pi


class Trajectory:
    """Base class: subclasses implement ``evaluate``."""

    name: str = "trajectory"
    period_s: float | None = None

    def evaluate(self, t_s: Arr) -> tuple[Arr, Arr, Arr]:
        raise NotImplementedError

    def sample(self, t_s: float) -> tuple[float, float, float]:
        y, yd, ydd = self.evaluate(np.array([t_s], dtype=float))
        return float(y[0]), float(yd[0]), float(ydd[0])

    @property
    def frequency_hz(self) -> float | None:
        return None if self.period_s is None else 1.0 / self.period_s


def _period_of(freqs: list[float]) -> float:
    """Common period of a set of frequencies (Hz), through their rational gcd."""
    fr = [Fraction(f).limit_denominator(10_000) for f in freqs]
    num = reduce(math.gcd, [f.numerator for f in fr])
    den = reduce(lambda a, b: a * b // math.gcd(a, b), [f.denominator for f in fr])
    return float(Fraction(den, num))


@dataclass
class MultiCosine(Trajectory):
    """y = c0 - Σ a_i cos(2π f_i t) (µm, Hz)."""

    c0_um: float
    amps_um: tuple[float, ...]
    freqs_hz: tuple[float, ...]
    name: str = "multi-cosine"

    def __post_init__(self) -> None:
        if len(self.amps_um) != len(self.freqs_hz) or not self.amps_um:
            raise ConfigError("MultiCosine: amps_um and freqs_hz must be non-empty and of equal length")
        if any(not f > 0.0 for f in self.freqs_hz):
            raise ConfigError(f"MultiCosine: frequencies must be > 0, got {self.freqs_hz}")
        self.period_s = _period_of(list(self.freqs_hz))

    def evaluate(self, t_s: Arr) -> tuple[Arr, Arr, Arr]:
        t = np.asarray(t_s, dtype=float)
        y = np.full_like(t, self.c0_um)
        yd = np.zeros_like(t)
        ydd = np.zeros_like(t)
        for a, f in zip(self.amps_um, self.freqs_hz):
            w = TWO_PI * f
            c, s = np.cos(w * t), np.sin(w * t)
            y -= a * c
            yd += a * w * s
            ydd += a * w * w * c
        return y, yd, ydd


class Sine(MultiCosine):
    """y = base + span/2 (1 - cos 2πft): starts at ``base_um`` at rest, spans ``span_um``."""

    def __init__(self, span_um: float, freq_hz: float, base_um: float = 0.0) -> None:
        if not span_um > 0.0:
            raise ConfigError(f"Sine: span_um={span_um} must be > 0")
        super().__init__(base_um + span_um / 2.0, (span_um / 2.0,), (freq_hz,),
                         name=f"sine {span_um:g} um {freq_hz:g} Hz")
        self.span_um = span_um


_TABLE_3_2: dict[str, tuple[float, tuple[float, ...], tuple[float, ...]]] = {
    "a": (3.0, (3.0,), (10.0,)),
    "b": (4.0, (1.0, 1.0, 1.0, 1.0), (1.0, 3.0, 5.0, 10.0)),
    "c": (3.0, (3.0,), (50.0,)),
    "d": (4.0, (1.0, 1.0, 1.0, 1.0), (10.0, 15.0, 40.0, 50.0)),
    "e": (3.0, (3.0,), (100.0,)),
    "f": (4.0, (1.0, 1.0, 1.0, 1.0), (30.0, 50.0, 70.0, 100.0)),
}


def table_3_2(profile: str, multi_amp_um: float = 1.0) -> MultiCosine:
    """Profile (a)-(f) of Table 3.2 (µm).

    The thesis prints the multi-sines as 4 - 4[cos + cos + cos + cos]; read literally they
    would start at -12 µm and span 32 µm, beyond any 12 µm stage. Like the single sines
    (3 - 3 cos, 6 µm peak to peak, starting at 0), they are taken to start at 0 at rest:
    4 - [cos + cos + cos + cos], each term 1 µm (``multi_amp_um``), spanning at most 8 µm.
    """
    key = profile.strip().lower().strip("()")
    if key not in _TABLE_3_2:
        raise ConfigError(f"table_3_2: unknown profile {profile!r}; choose one of a, b, c, d, e, f")
    c0, amps, freqs = _TABLE_3_2[key]
    if len(amps) > 1:
        amps = tuple(multi_amp_um for _ in amps)
        c0 = multi_amp_um * len(amps)
    return MultiCosine(c0, amps, freqs, name=f"table 3.2 ({key})")


class PseudoTriangle(Trajectory):
    """§4.5.2: constant velocity over ``cv_fraction`` of the period across ``cv_span_um``,
    joined by constant-acceleration turnarounds. Starts at ``base_um`` (the bottom apex) at rest.

    The total span is cv_span_um + V·Ta/2 with V = cv_span/(cv_fraction·T/2) and
    Ta = (1 - cv_fraction)·T/2 the duration of one turnaround.
    """

    def __init__(self, cv_span_um: float = 2.4, freq_hz: float = 50.0, cv_fraction: float = 0.8,
                 base_um: float = 0.0) -> None:
        if not cv_span_um > 0.0 or not freq_hz > 0.0:
            raise ConfigError(f"PseudoTriangle: cv_span_um={cv_span_um} and freq_hz={freq_hz} must be > 0")
        if not 0.0 < cv_fraction < 1.0:
            raise ConfigError(f"PseudoTriangle: cv_fraction={cv_fraction} must be in (0, 1)")
        self.name = f"pseudo-triangle {cv_span_um:g} um {freq_hz:g} Hz"
        self.period_s = 1.0 / freq_hz
        T = self.period_s
        self.L = cv_span_um
        self.base = base_um
        self.Tc = cv_fraction * T / 2.0
        self.Ta = (1.0 - cv_fraction) * T / 2.0
        self.V = self.L / self.Tc
        self.a = 2.0 * self.V / self.Ta
        self.span_um = self.L + self.V * self.Ta / 2.0

    def evaluate(self, t_s: Arr) -> tuple[Arr, Arr, Arr]:
        t = np.asarray(t_s, dtype=float)
        T, Ta, Tc, V, a = self.period_s, self.Ta, self.Tc, self.V, self.a
        assert T is not None
        tau = np.mod(t, T)
        y1 = V * Ta / 4.0
        top = self.span_um
        t1, t2, t3, t4 = Ta / 2, Ta / 2 + Tc, 1.5 * Ta + Tc, 1.5 * Ta + 2 * Tc
        conds = [tau < t1, tau < t2, tau < t3, tau < t4]
        tc = Ta + Tc
        y = np.select(conds, [0.5 * a * tau**2, y1 + V * (tau - t1), top - 0.5 * a * (tau - tc)**2,
                              top - y1 - V * (tau - t3)], 0.5 * a * (T - tau)**2)
        yd = np.select(conds, [a * tau, np.full_like(tau, V), -a * (tau - tc), np.full_like(tau, -V)],
                       -a * (T - tau))
        ydd = np.select(conds, [np.full_like(tau, a), np.zeros_like(tau), np.full_like(tau, -a),
                                np.zeros_like(tau)], np.full_like(tau, a))
        return y + self.base, yd, ydd


def _shaped_step(tau: Arr, wn: float) -> tuple[Arr, Arr, Arr]:
    """Unit step through ωn²/(s + ωn)² (ζ = 1) and its derivatives; 0 for tau < 0."""
    tp = np.maximum(tau, 0.0)
    ex = np.exp(-wn * tp)
    on = tau >= 0.0
    s = np.where(on, 1.0 - (1.0 + wn * tp) * ex, 0.0)
    sd = np.where(on, wn * wn * tp * ex, 0.0)
    sdd = np.where(on, wn * wn * (1.0 - wn * tp) * ex, 0.0)
    return s, sd, sdd


class Steps(Trajectory):
    """Set-points ``levels[i]`` from ``times[i]`` on (levels[0] from t = 0), with shaped jumps."""

    def __init__(self, times_s: list[float], levels_um: list[float],
                 wn_rad_s: float = TWO_PI * 100.0) -> None:
        if len(times_s) != len(levels_um) or not levels_um:
            raise ConfigError("Steps: times_s and levels_um must be non-empty and of equal length")
        if any(b <= a for a, b in zip(times_s, times_s[1:])):
            raise ConfigError("Steps: times_s must be strictly increasing")
        self.times = [float(x) for x in times_s]
        self.levels = [float(x) for x in levels_um]
        self.wn = wn_rad_s
        self.name = f"steps ({len(levels_um)} levels)"

    def evaluate(self, t_s: Arr) -> tuple[Arr, Arr, Arr]:
        t = np.asarray(t_s, dtype=float)
        y = np.full_like(t, self.levels[0])
        yd = np.zeros_like(t)
        ydd = np.zeros_like(t)
        for i in range(1, len(self.levels)):
            d = self.levels[i] - self.levels[i - 1]
            s, sd, sdd = _shaped_step(t - self.times[i], self.wn)
            y += d * s
            yd += d * sd
            ydd += d * sdd
        return y, yd, ydd


class Hold(Trajectory):
    """y = ``level_um`` at rest (ẏ = ÿ = 0): a constant set point, nothing to track.

    ``period_s`` is the period of the trajectory it stands in for, so that a run of n periods and
    e_F's window (the last two periods) are those of that trajectory: the closed-loop noise floor
    (``piezo_hil.bench``) holds with the controller of a sine row for as long as the row runs."""

    def __init__(self, level_um: float = 0.0, period_s: float | None = None) -> None:
        if period_s is not None and not period_s > 0.0:
            raise ConfigError(f"Hold: period_s={period_s} must be > 0 (or None)")
        self.level = float(level_um)
        self.period_s = None if period_s is None else float(period_s)
        self.name = f"hold {self.level:g} um"

    def evaluate(self, t_s: Arr) -> tuple[Arr, Arr, Arr]:
        t = np.asarray(t_s, dtype=float)
        return np.full_like(t, self.level), np.zeros_like(t), np.zeros_like(t)


class Square(Trajectory):
    """Periodic square wave between ``low_um`` and ``high_um``: rises at nT, falls at nT + duty·T,
    each jump shaped as in :class:`Steps`. Starts at ``low_um`` at rest (the first rise at t = 0)."""

    def __init__(self, low_um: float, high_um: float, period_s: float, duty: float = 0.5,
                 wn_rad_s: float = TWO_PI * 100.0) -> None:
        if not period_s > 0.0 or not 0.0 < duty < 1.0:
            raise ConfigError(f"Square: period_s={period_s} must be > 0 and duty={duty} in (0, 1)")
        self.low, self.high = float(low_um), float(high_um)
        self.period_s = float(period_s)
        self.duty = duty
        self.wn = wn_rad_s
        self.name = f"square {high_um - low_um:g} um {1.0 / period_s:g} Hz"
        # periods back that still matter: exp(-wn t) (1 + wn t) < 1e-16
        self._back = int(math.ceil(45.0 / (wn_rad_s * period_s))) + 1

    def evaluate(self, t_s: Arr) -> tuple[Arr, Arr, Arr]:
        t = np.asarray(t_s, dtype=float)
        T = self.period_s
        assert T is not None
        n = np.floor(t / T)
        d = self.high - self.low
        y = np.full_like(t, self.low)
        yd = np.zeros_like(t)
        ydd = np.zeros_like(t)
        for k in range(self._back, -1, -1):
            start = (n - k) * T
            valid = (n - k) >= 0
            for t_j, sign in ((start, 1.0), (start + self.duty * T, -1.0)):
                s, sd, sdd = _shaped_step(t - t_j, self.wn)
                m = np.where(valid, sign * d, 0.0)
                y += m * s
                yd += m * sd
                ydd += m * sdd
        return y, yd, ydd


class FromSamples(Trajectory):
    """Arbitrary samples (t, y), smoothed and differentiated by a GCV cubic smoothing spline.

    ``lam`` fixes the smoothing instead (larger: smoother). Outside the samples the
    trajectory holds its end values at rest.
    """

    def __init__(self, t_s: Arr, y_um: Arr, lam: float | None = None, period_s: float | None = None,
                 name: str = "from samples") -> None:
        from scipy.interpolate import make_smoothing_spline

        t = np.asarray(t_s, dtype=float)
        y = np.asarray(y_um, dtype=float)
        if t.ndim != 1 or t.shape != y.shape:
            raise DataError(f"trajectory samples: t and y must be 1-D of equal length, got {t.shape} and {y.shape}")
        if t.size < 5:
            raise DataError(f"trajectory samples: need at least 5 samples, got {t.size}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
            bad = int(np.flatnonzero(~(np.isfinite(t) & np.isfinite(y)))[0])
            raise DataError(f"trajectory samples: NaN or infinite value at row {bad}")
        if np.any(np.diff(t) <= 0.0):
            bad = int(np.flatnonzero(np.diff(t) <= 0.0)[0]) + 1
            raise DataError(f"trajectory samples: time is not strictly increasing at row {bad} (t={t[bad]} s)")
        # fit on a normalised time axis (well conditioned whatever the time scale);
        # ``lam`` refers to that axis
        self.t0, self.t1 = float(t[0]), float(t[-1])
        self._scale = 1.0 / (self.t1 - self.t0)
        x = (t - self.t0) * self._scale
        ys = float(np.std(y)) or 1.0
        self._ym, self._ys = float(np.mean(y)), ys
        try:
            self._spl = make_smoothing_spline(x, (y - self._ym) / ys, lam=lam)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise DataError(f"trajectory samples: the smoothing spline cannot be fitted ({exc})") from None
        self._d1 = self._spl.derivative(1)
        self._d2 = self._spl.derivative(2)
        self.period_s = period_s
        self.name = name

    def evaluate(self, t_s: Arr) -> tuple[Arr, Arr, Arr]:
        t = np.asarray(t_s, dtype=float)
        x = (np.clip(t, self.t0, self.t1) - self.t0) * self._scale
        inside = (t >= self.t0) & (t <= self.t1)
        k = self._scale
        y = self._ym + self._ys * self._spl(x)
        yd = np.where(inside, self._ys * k * self._d1(x), 0.0)
        ydd = np.where(inside, self._ys * k * k * self._d2(x), 0.0)
        return np.asarray(y, dtype=float), np.asarray(yd, dtype=float), np.asarray(ydd, dtype=float)


def from_file(path: str | Path, t_col: str = "t_s", y_col: str = "y_um", lam: float | None = None,
              period_s: float | None = None) -> FromSamples:
    """Read a CSV with a header naming ``t_col`` (s) and ``y_col`` (µm)."""
    p = Path(path)
    try:
        with p.open(newline="") as f:
            rd = csv.DictReader(f)
            if rd.fieldnames is None or t_col not in rd.fieldnames or y_col not in rd.fieldnames:
                raise DataError(f"{p.name}: needs columns {t_col!r} and {y_col!r}, has {rd.fieldnames}")
            ts, ys = [], []
            for i, row in enumerate(rd, start=2):
                try:
                    ts.append(float(row[t_col]))
                    ys.append(float(row[y_col]))
                except (TypeError, ValueError):
                    raise DataError(f"{p.name}: line {i}: not a number in {t_col!r} or {y_col!r}") from None
    except OSError as exc:
        raise DataError(f"cannot read trajectory file {p}: {exc}") from None
    return FromSamples(np.array(ts), np.array(ys), lam=lam, period_s=period_s, name=p.name)


@dataclass(frozen=True)
class TrajectoryLimits:
    """What the stage may be asked for: range (µm), speed (µm/s), acceleration (µm/s²)."""

    y_min_um: float
    y_max_um: float
    v_max_um_s: float
    a_max_um_s2: float = math.inf

    def __post_init__(self) -> None:
        if not self.y_min_um < self.y_max_um:
            raise ConfigError(f"limits: y_min_um={self.y_min_um} must be below y_max_um={self.y_max_um}")
        if not self.v_max_um_s > 0.0 or not self.a_max_um_s2 > 0.0:
            raise ConfigError("limits: v_max_um_s and a_max_um_s2 must be > 0")


@dataclass(frozen=True)
class Reference:
    """A trajectory evaluated on a uniform grid: arrays of t, y, ẏ, ÿ."""

    t_s: Arr
    y_um: Arr
    yd_um_s: Arr
    ydd_um_s2: Arr
    name: str
    period_s: float | None


def check_trajectory(traj: Trajectory, duration_s: float, rate_hz: float,
                     limits: TrajectoryLimits) -> Reference:
    """Evaluate ``traj`` on the control grid and refuse it, saying why, if it leaves the range
    or exceeds the speed or acceleration limit anywhere. Nothing moves before this passes."""
    if not duration_s > 0.0 or not rate_hz > 0.0:
        raise TrajectoryError(f"{traj.name}: duration_s={duration_s} and rate_hz={rate_hz} must be > 0")
    n = int(round(duration_s * rate_hz))
    t = np.arange(n, dtype=float) / rate_hz
    y, yd, ydd = traj.evaluate(t)
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(yd)) and np.all(np.isfinite(ydd))):
        raise TrajectoryError(f"{traj.name}: not finite at t={t[~np.isfinite(y + yd + ydd)][0]:.6g} s")
    checks = (
        (y > limits.y_max_um, y, f"above the top of the range, {limits.y_max_um:g} um", "um"),
        (y < limits.y_min_um, y, f"below the bottom of the range, {limits.y_min_um:g} um", "um"),
        (np.abs(yd) > limits.v_max_um_s, yd, f"faster than the limit of {limits.v_max_um_s:g} um/s", "um/s"),
        (np.abs(ydd) > limits.a_max_um_s2, ydd,
         f"accelerating beyond the limit of {limits.a_max_um_s2:g} um/s^2", "um/s^2"),
    )
    for bad, val, why, unit in checks:
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            worst = float(np.max(np.abs(val[bad]))) if unit != "um" else float(val[bad][np.argmax(np.abs(val[bad] - val[i]))])
            raise TrajectoryError(f"{traj.name}: refused - at t={t[i]:.6g} s it is {val[i]:.6g} {unit}, {why} "
                                  f"(worst {worst:.6g} {unit})")
    return Reference(t, y, yd, ydd, traj.name, traj.period_s)
