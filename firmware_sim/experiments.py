"""The thesis's open-loop experiments, run on a twin (used by the calibration tests and figures).

Inputs are control voltages u (V, amplifier input) turned into DAC codes; outputs are the
measured displacement (µm, from ADC codes), the saturation flags and the true displacement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.twin import Twin


@dataclass(frozen=True)
class Record:
    t_s: np.ndarray
    u_v: np.ndarray
    y_um: np.ndarray  # measured (ADC) displacement
    saturated: np.ndarray
    true_um: np.ndarray


def ramp_path(u_points: list[float], rate_v_per_s: float, fs_hz: float, u_start: float) -> np.ndarray:
    """Piecewise-linear input from u_start through u_points at a constant rate (V/s)."""
    parts = []
    u0 = u_start
    for u1 in u_points:
        n = max(1, int(round(abs(u1 - u0) / rate_v_per_s * fs_hz)))
        parts.append(u0 + (u1 - u0) * np.arange(1, n + 1) / n)
        u0 = u1
    return np.concatenate(parts)


def hold(u_v: float, seconds: float, fs_hz: float) -> np.ndarray:
    return np.full(int(round(seconds * fs_hz)), float(u_v))


def run(twin: Twin, u_v: np.ndarray) -> Record:
    """Drive the twin open loop with u_v (one value per sample)."""
    cal = twin.calibration
    codes = np.clip(np.rint((np.asarray(u_v) - cal.dac_v_min) / cal.dac_lsb_v), 0, cal.dac_code_max)
    t0 = twin.time_s
    blk = twin.run_block(codes.astype(np.int64))
    y = cal.adc_v_min + (blk.adc_codes - cal.adc_code_min) * cal.adc_lsb_v
    t = t0 + (np.arange(codes.size) + 1) * twin.dt_s
    return Record(t, np.asarray(u_v, dtype=float), y * cal.sensor_um_per_v, blk.saturated, blk.true_um)


RATE = 0.1  # V/s, the thesis's pseudo-static rate (§2.2.3)


def initialise(twin: Twin, u_now: float = 0.0) -> Record:
    """Full-loop initialisation (§2.2.3, §3.2.1): u_now -> +10 V -> -2 V at 0.1 V/s, 10 s hold."""
    fs = twin.sample_rate_hz
    u = np.concatenate([ramp_path([10.0, -2.0], RATE, fs, u_now), hold(-2.0, 10.0, fs)])
    return run(twin, u)


def major_loop(twin: Twin) -> tuple[Record, Record]:
    """After initialisation: -2 -> +7 -> -2 V at 0.1 V/s; returns (ascending, descending)."""
    fs = twin.sample_rate_hz
    up = run(twin, ramp_path([7.0], RATE, fs, -2.0))
    down = run(twin, ramp_path([-2.0], RATE, fs, 7.0))
    return up, down


def triangle(twin: Twin, u_lo: float, u_hi: float, rate: float, periods: int) -> Record:
    """Triangle between u_lo and u_hi at rate (V/s), starting at u_lo going up (Fig. 3.3)."""
    pts = [u_hi, u_lo] * periods
    return run(twin, ramp_path(pts, rate, twin.sample_rate_hz, u_lo))


def bin_branch(u: np.ndarray, y: np.ndarray, grid: np.ndarray, width: float) -> np.ndarray:
    """Mean of y over |u - g| < width/2 for each grid point (noise-averaged branch)."""
    out = np.full(grid.size, np.nan)
    order = np.argsort(u)
    us, ys = u[order], y[order]
    cs = np.concatenate([[0.0], np.cumsum(ys)])
    lo = np.searchsorted(us, grid - width / 2)
    hi = np.searchsorted(us, grid + width / 2)
    ok = hi > lo
    out[ok] = (cs[hi[ok]] - cs[lo[ok]]) / (hi[ok] - lo[ok])
    return out
