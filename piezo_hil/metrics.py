"""Tracking performance indices (§3.4.3) and Table 3.3's max error % / MSE.

    L2[e] = sqrt(1/Tf ∫ e² dt)      (I1, RMS error over the run)
    e_M   = max |e|                 (I2, transient)
    e_F   = max |e| over the last two periods   (I3, final accuracy)
    max error % = e_M / range · 100,  MSE = mean(e²)   (Table 3.3, µm²)

with e = y - y_d. Computed on the measured position, and - on the twin - also on the
true position (``tracking_metrics_pair``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike

from piezo_hil.errors import DataError


@dataclass(frozen=True)
class TrackingMetrics:
    e_M_nm: float
    L2_nm: float
    e_F_nm: float
    max_error_pct: float
    mse_um2: float
    range_um: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def tracking_metrics(t_s: ArrayLike, y_um: ArrayLike, yd_um: ArrayLike, period_s: float | None,
                     range_um: float | None = None) -> TrackingMetrics:
    """Indices of §3.4.3 on uniformly or non-uniformly sampled data.

    ``period_s=None`` (aperiodic) takes e_F over the last 10 % of the run. ``range_um`` defaults
    to the span of y_d.
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(y_um, dtype=float)
    yd = np.asarray(yd_um, dtype=float)
    if not (t.shape == y.shape == yd.shape) or t.ndim != 1 or t.size < 2:
        raise DataError(f"metrics: t, y, y_d must be 1-D of one length >= 2, got {t.shape}, {y.shape}, {yd.shape}")
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(yd))):
        raise DataError("metrics: y or y_d contains NaN or infinite values")
    e = y - yd
    Tf = float(t[-1] - t[0])
    if Tf <= 0.0:
        raise DataError("metrics: the run has zero duration")
    dt = float(t[1] - t[0])
    if period_s is not None and 2.0 * period_s > Tf + 1.5 * dt:   # a run of n periods ends one sample short
        raise DataError(f"metrics: the run ({Tf:g} s) is shorter than two periods ({2 * period_s:g} s)")
    l2 = float(np.sqrt(np.trapezoid(e * e, t) / Tf))
    em = float(np.max(np.abs(e)))
    t_final = t[-1] - (2.0 * period_s if period_s is not None else 0.1 * Tf)
    ef = float(np.max(np.abs(e[t >= t_final - 1e-12])))
    rng = float(np.ptp(yd)) if range_um is None else float(range_um)
    pct = 100.0 * em / rng if rng > 0.0 else float("nan")
    mse = float(np.mean(e * e))
    return TrackingMetrics(em * 1e3, l2 * 1e3, ef * 1e3, pct, mse, rng)


def tracking_metrics_pair(t_s: ArrayLike, y_meas_um: ArrayLike, y_true_um: ArrayLike | None,
                          yd_um: ArrayLike, period_s: float | None,
                          range_um: float | None = None) -> dict[str, TrackingMetrics]:
    """``{"measured": ..., "true": ...}`` (the latter only when the true position is known)."""
    out = {"measured": tracking_metrics(t_s, y_meas_um, yd_um, period_s, range_um)}
    if y_true_um is not None:
        out["true"] = tracking_metrics(t_s, y_true_um, yd_um, period_s, range_um)
    return out


def window_max_um(x_um: ArrayLike, rate_hz: float, window_s: float, remove_mean: bool) -> np.ndarray:
    """max |x| (µm) over each consecutive window of ``window_s`` (e_F's two periods) of a record,
    each window's own mean removed first with ``remove_mean``; a last, partial window is dropped."""
    x = np.asarray(x_um, dtype=float)
    n = int(round(window_s * rate_hz))
    if n < 2 or x.size < n:
        raise ValueError(f"window_max_um: need at least one window of {n} >= 2 samples, got {x.size}")
    w = x[: (x.size // n) * n].reshape(-1, n)
    if remove_mean:
        w = w - w.mean(axis=1, keepdims=True)
    return np.max(np.abs(w), axis=1)


def noise_floor_nm(y_um: ArrayLike, rate_hz: float, window_s: float) -> float:
    """The open-loop sensor-noise floor of e_F (nm) from a record of the stage held still: max
    |y - mean y| over consecutive windows of ``window_s`` (e_F's two periods), each window's own mean
    removed (creep drift is slow), averaged over the windows."""
    return float(np.mean(window_max_um(y_um, rate_hz, window_s, remove_mean=True)) * 1e3)


@dataclass(frozen=True)
class NoiseFloor:
    """A noise floor of e_F from a record of (noise) error: ``e_F_nm`` its max |·| over the last two
    periods (e_F's window), ``window_mean_nm`` (min, max) the max |·| over every two-period window
    taken, averaged over the ``windows`` (the statistic of :func:`noise_floor_nm`, without removing
    each window's mean: e_F does not), ``rms_nm`` the RMS over those windows."""

    e_F_nm: float
    window_mean_nm: float
    window_min_nm: float
    window_max_nm: float
    windows: int
    rms_nm: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def closed_loop_floor(t_s: ArrayLike, y_um: ArrayLike, yd_um: ArrayLike, period_s: float, row_duration_s: float,
                      settle_s: float) -> NoiseFloor:
    """The closed-loop floor of e_F from a hold run's record (t, measured y, the constant y_d: a
    controller with nothing to track): e_F exactly as a tracking row's, through
    :func:`tracking_metrics` on the first ``row_duration_s`` (the row's run, e = y - y_d on the
    measured position); the window statistic over the two-period windows from ``settle_s`` on."""
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(y_um, dtype=float)
    yd = np.asarray(yd_um, dtype=float)
    if not (t.shape == y.shape == yd.shape) or t.ndim != 1 or t.size < 2:
        raise DataError(f"closed_loop_floor: t, y, y_d must be 1-D of one length >= 2, got {t.shape}, {y.shape}, "
                        f"{yd.shape}")
    dt = float(t[1] - t[0])
    n_row = int(round(row_duration_s / dt))
    if n_row > t.size:
        raise DataError(f"closed_loop_floor: the hold ({t.size} samples) is shorter than the row ({n_row})")
    ef = tracking_metrics(t[:n_row], y[:n_row], yd[:n_row], period_s).e_F_nm
    return _window_floor(ef, (y - yd)[int(round(settle_s / dt)):], 1.0 / dt, period_s)


def _window_floor(e_F_nm: float, e_um: np.ndarray, rate_hz: float, period_s: float) -> NoiseFloor:
    """A :class:`NoiseFloor` with ``e_F_nm`` and the two-period window statistic and RMS of ``e_um``
    (over its whole windows)."""
    w = window_max_um(e_um, rate_hz, 2.0 * period_s, remove_mean=False) * 1e3
    n = w.size * int(round(2.0 * period_s * rate_hz))
    return NoiseFloor(e_F_nm, float(np.mean(w)), float(np.min(w)), float(np.max(w)), int(w.size),
                      float(np.sqrt(np.mean(e_um[:n] ** 2)) * 1e3))


def tracking_noise_floor(e_a_um: ArrayLike, e_b_um: ArrayLike, rate_hz: float, period_s: float,
                         last_periods: int = 10) -> NoiseFloor:
    """The noise part of a tracking error, from two runs that differ only in the draw of the sensor
    noise (same plant state, same controller, same reference): d = (e_a - e_b)/√2 over the last
    ``last_periods`` periods holds the noise the loop leaves (S·n, of the same statistics as in
    either run) and none of the periodic residual, which the two share. e_F and the window
    statistic of d, as for the other floors."""
    a = np.asarray(e_a_um, dtype=float)
    b = np.asarray(e_b_um, dtype=float)
    n = int(round(last_periods * period_s * rate_hz))
    if a.shape != b.shape or a.ndim != 1 or a.size < n or last_periods < 2:
        raise DataError(f"tracking_noise_floor: two 1-D errors of one length ≥ {last_periods} periods "
                        f"({n} samples, at least 2 periods) needed, got {a.shape} and {b.shape}")
    d = (a - b)[-n:] / np.sqrt(2.0)
    m = int(round(2.0 * period_s * rate_hz))
    return _window_floor(float(np.max(np.abs(d[-m:])) * 1e3), d, rate_hz, period_s)
