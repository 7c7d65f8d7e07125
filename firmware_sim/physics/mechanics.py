"""Stage mechanics: lightly damped modes in parallel (modal sum), unit DC gain.

    y(s)/q(s) = Σ_i a_i ω_i² / (s² + 2ζ_i ω_i s + ω_i²),   Σ a_i = 1              (§3.2.2)

q is the actuator's free displacement (after relaxation), y the stage displacement seen
by the sensor. Continuous-time here; discretised exactly in ``lti``.
"""

from __future__ import annotations

import numpy as np

from firmware_sim.params import MechanicsParams
from firmware_sim.physics.lti import StateSpace


def mechanics_system(p: MechanicsParams) -> StateSpace:
    """Input q (µm), output y (µm); states (y_i, ẏ_i) per mode."""
    n = len(p.mode_hz)
    a = np.zeros((2 * n, 2 * n))
    b = np.zeros((2 * n, 1))
    c = np.zeros((1, 2 * n))
    for i, (f, z, r) in enumerate(zip(p.mode_hz, p.damping, p.residue)):
        w = 2.0 * np.pi * f
        a[2 * i, 2 * i + 1] = 1.0
        a[2 * i + 1, 2 * i] = -w * w
        a[2 * i + 1, 2 * i + 1] = -2.0 * z * w
        b[2 * i + 1, 0] = r * w * w
        c[0, 2 * i] = 1.0
    return StateSpace(a, b, c, np.zeros((1, 1)))


def frequency_response(p: MechanicsParams, f_hz: np.ndarray) -> np.ndarray:
    """Analytic complex response y/q at f_hz."""
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    h = np.zeros_like(s)
    for f, z, r in zip(p.mode_hz, p.damping, p.residue):
        w = 2.0 * np.pi * f
        h = h + r * w * w / (s * s + 2.0 * z * w * s + w * w)
    return h
