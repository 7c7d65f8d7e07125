"""The ARC's feedback loop linearised about a held point, and its sensitivity to sensor noise.

With nothing to track (ẏ_d = 0, y_d constant) the ARC of eq. 3.12-3.15 with forward-difference
integration is, for small deviations about the held point (x1, x2) = (y, u), the linear filter

    u = dt/(z - 1 + θ̂3 dt) · (-c(z) e),        e = y_meas - y_d
    c(z) = k - θ̂2 + (γ4 + γ2 x1² + γ3 x2²) dt z⁻¹/(1 - z⁻¹)                 θ̂2, θ̂3, θ̂4 adapting
           + Σ_n γ_n dt [cos ψ_n (z⁻¹ cos Ω_n - z⁻²) + sin ψ_n z⁻¹ sin Ω_n] / (1 - 2 z⁻¹ cos Ω_n + z⁻²)

(each harmonic pair adapted on its basis turned by ψ_n is a resonator at Ω_n = 2π n f dt; the
adaptation uses e of the ticks before, hence z⁻¹; vs2 = h²e/4ε is left out, h²/4ε ≪ k). With the
stage's response P(z) from u to y_meas the loop gain is L = P·dt/(z - 1 + θ̂3 dt)·c and the sensor
noise n reaches the measured error as e = S·n, S = 1/(1 + L).

Bode's sensitivity integral for a sampled loop (L strictly proper, closed loop stable, no
open-loop pole outside the unit circle): the mean of ln|S| over 0..Nyquist is 0. By Jensen's
inequality the mean of |S|² is then at least 1: for white noise, no such feedback loop makes the
measured error quieter than the noise itself (docs/control.md, "Noise floors").

``step_fit_plant`` is P(z) from §3.2.2's step fit: k_u [a/(1 + τ1 s) + (1 - a)/(1 + τ2 s)], each
term discretised so that its step response at the samples is the fit's, times the fit's delay td
(whole samples and a linear interpolation for the fraction). td is measured through the bridge and
already holds the sampling's delay (as in ``harmonic_adapt_phases``); the one tick a computed input
waits to be applied is the z⁻¹ of the ARC's integrator dt/(z - 1 + θ̂3 dt). On the twin at 10 kHz
this P is within 5 µs of the twin's exact discretised dynamics (``scripts/arc_loop_margin.py``)
in phase from 20 to 2000 Hz (1.6°), in gain within 12 % to 1 kHz (its filters and modes above).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from piezo_hil.control.arc import ARCConfig
from piezo_hil.errors import ConfigError

CArr = NDArray[np.complex128]


def step_fit_plant(f_hz: ArrayLike, step_fit: object, ku_um_per_v: float, rate_hz: float) -> CArr:
    """P(e^{j2πf/fs}) (µm/V) of the identified step dynamics scaled by the slope k_u."""
    f = np.asarray(f_hz, dtype=float)
    a, t1, t2, td = (float(getattr(step_fit, n)) for n in ("fast_fraction", "tau1_s", "tau2_s", "delay_s"))
    dt = 1.0 / float(rate_hz)
    zi = np.exp(-2j * np.pi * f * dt)
    p = np.zeros_like(zi)
    for w, tau in ((a, t1), (1.0 - a, t2)):
        al = math.exp(-dt / tau)
        p = p + w * (1.0 - al) / (1.0 - al * zi)               # w/(1 + τ s), step-invariant, no hold lag
    d = max(td / dt, 0.0)
    n, phi = int(math.floor(d)), d - math.floor(d)
    delay = (1.0 - phi) * zi ** n + phi * zi ** (n + 1)
    return ku_um_per_v * p * delay


def arc_hold_loop(f_hz: ArrayLike, cfg: ARCConfig, plant: CArr, rate_hz: float,
                  harmonics: Sequence[int] = (), freq_hz: float | None = None,
                  adapt_phase_rad: Sequence[float] | None = None, x1_um: float = 0.0, x2_v: float = 0.0) -> CArr:
    """L(e^{j2πf/fs}) of the ARC (``cfg`` at θ̂ = θ̂(0)) holding still at (x1, x2) around ``plant``
    (P on the same frequencies), with the time-harmonic resonators of ``harmonics`` of ``freq_hz``
    (adapted on the basis turned by ``adapt_phase_rad``, default 0: eq. 3.15)."""
    f = np.asarray(f_hz, dtype=float)
    hs = tuple(int(n) for n in harmonics)
    if hs and (freq_hz is None or not freq_hz > 0.0):
        raise ConfigError("arc_hold_loop: harmonics need the fundamental freq_hz > 0")
    if cfg.n_params != 4 + 2 * len(hs):
        raise ConfigError(f"arc_hold_loop: {cfg.n_params} parameters, but 4 + 2 × {len(hs)} harmonics")
    psi = tuple(adapt_phase_rad) if adapt_phase_rad is not None else (0.0,) * len(hs)
    if len(psi) != len(hs):
        raise ConfigError(f"arc_hold_loop: one adaptation phase per harmonic, got {len(psi)} for {len(hs)}")
    dt = 1.0 / float(rate_hz)
    z = np.exp(2j * np.pi * f * dt)
    zi = 1.0 / z
    g = cfg.gamma
    th2, th3 = cfg.theta0[1], cfg.theta0[2]
    c = (cfg.k - th2) + (g[3] + g[1] * x1_um ** 2 + g[2] * x2_v ** 2) * dt * zi / (1.0 - zi)
    for j, (n, p) in enumerate(zip(hs, psi)):
        om = 2.0 * math.pi * float(freq_hz) * n * dt              # type: ignore[operator]
        cw, sw = math.cos(om), math.sin(om)
        gn = g[4 + 2 * j]
        c = c + gn * dt * (math.cos(p) * (zi * cw - zi ** 2) + math.sin(p) * zi * sw) / (1.0 - 2.0 * cw * zi + zi ** 2)
    return plant * dt / (z - 1.0 + th3 * dt) * c


def noise_gain(S: ArrayLike) -> float:
    """RMS(S·n)/RMS(n) for white n: sqrt(mean |S|²) over a uniform grid of 0..Nyquist."""
    s = np.abs(np.asarray(S))
    return float(np.sqrt(np.mean(s * s)))


def bode_mean_log(S: ArrayLike) -> float:
    """mean ln|S| over a uniform grid of 0..Nyquist (Bode's integral / π): 0 for a stable loop
    with no open-loop pole outside the unit circle."""
    return float(np.mean(np.log(np.abs(np.asarray(S)))))

