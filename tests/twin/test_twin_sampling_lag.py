"""The twin's input-to-sensor lag does not depend on its sample rate (docs/twin.md, "Discretisation").

A sampled plant's lag, measured against the held input's centre (kT + T/2) with each reading at
the end of its sample ((k+1)T), is the physical lag of the chain whatever T is. The twin used to
drive the stage with the hysteresis output at the end of each sample, which ran about half a
sample ahead: 19 µs less lag at 10 kHz than at 50 kHz. It now uses the sample's mean input.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.twin import Twin, interval_mean_weight


def _lag_us(rate_hz: int, f_hz: float, seed: int = 3) -> float:
    tw = Twin("p753_e501", sample_rate_hz=rate_hz, seed=seed)
    hold = tw.dac_code(2.0)
    for _ in range(int(0.2 * rate_hz)):
        tw.step(hold)
    dt = 1.0 / rate_hz
    n = int(round(20 / f_hz * rate_hz))
    k = np.arange(n)
    u = 2.0 + 0.05 * np.sin(2 * math.pi * f_hz * k * dt)
    y = np.array([tw.adc_um(tw.step(tw.dac_code(float(x)))[0]) for x in u])
    keep = slice(int(5 / f_hz * rate_hz), n)

    def phase(x: np.ndarray, t: np.ndarray) -> float:
        return float(np.angle(np.sum((x - x.mean()) * np.exp(-2j * math.pi * f_hz * t))))

    lag = (phase(u[keep], k[keep] * dt + dt / 2) - phase(y[keep], (k[keep] + 1) * dt)) % (2 * math.pi)
    return lag / (2 * math.pi * f_hz) * 1e6


@pytest.mark.parametrize("f_hz", [100.0, 1000.0])
def test_the_lag_is_the_same_at_10_and_50_khz(f_hz: float) -> None:
    lag10, lag50 = _lag_us(10_000, f_hz), _lag_us(50_000, f_hz)
    assert 150.0 < lag50 < 600.0          # the chain's own lag: sensor, amplifier, dynamics
    assert abs(lag10 - lag50) < 5.0, (lag10, lag50)


def test_the_interval_mean_weight_is_the_mean_of_the_amplifier_output() -> None:
    for decay in (0.999, 0.9, 0.5, 0.2, 0.01):
        tau_over_dt = -1.0 / math.log(decay)
        t = np.linspace(0.0, 1.0, 200_001)
        v = np.exp(-t / tau_over_dt)                 # V(t) from V[k] = 1 toward the held target 0
        mean = float(np.trapezoid(v, t)) if hasattr(np, "trapezoid") else float(np.trapz(v, t))
        w = interval_mean_weight(decay)
        assert w * 1.0 + (1.0 - w) * decay == pytest.approx(mean, rel=1e-6)
    assert interval_mean_weight(0.999999) == pytest.approx(0.5, abs=1e-4)
    assert interval_mean_weight(0.0) == 0.0
