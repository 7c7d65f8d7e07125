"""Amplifier (E-501/E-505 class): gain, output rails, first-order bandwidth, current limit.

Continuous model, with u the DAC voltage held over one sample (ZOH):

    dV/dt = (clamp(G·u, V_lo, V_hi) - V) / τ_a,   τ_a = 1/(2π f_a)
    |dV/dt| <= I_max / C                           (current into the actuator capacitance)

The linear part is discretised exactly (V <- target + (V - target)·exp(-dt/τ_a)); the slew
limit is applied to the per-sample change (|ΔV| <= dt·I_max/C), which is exact whenever
the limit is either inactive or active for the whole sample.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter

from firmware_sim.params import AmplifierParams


class Amplifier:
    def __init__(self, p: AmplifierParams, dt_s: float, v0: float = 0.0) -> None:
        self.gain = p.gain
        self.v_lo = p.v_out_min
        self.v_hi = p.v_out_max
        self.decay = math.exp(-dt_s * 2.0 * math.pi * p.bandwidth_hz)
        self.slew_v_per_s = p.current_limit_a / p.load_capacitance_f
        self.max_step_v = self.slew_v_per_s * dt_s
        self.v = min(max(v0, self.v_lo), self.v_hi)  # output voltage (V)

    def target(self, u_v: float) -> float:
        t = self.gain * u_v
        return self.v_lo if t < self.v_lo else self.v_hi if t > self.v_hi else t

    def step(self, u_v: float) -> float:
        """Advance one sample with input u_v held; returns the output voltage (V) at its end."""
        t = self.gain * u_v
        if t < self.v_lo:
            t = self.v_lo
        elif t > self.v_hi:
            t = self.v_hi
        v = self.v
        dv = (v - t) * self.decay + t - v
        m = self.max_step_v
        if dv > m:
            dv = m
        elif dv < -m:
            dv = -m
        v += dv
        self.v = v
        return v

    def step_block(self, u_v: np.ndarray) -> np.ndarray:
        """``step`` over an array of held inputs; returns the output at the end of each sample.

        The linear part runs as one first-order filter; if the current limit would be hit
        anywhere, the block is run sample by sample instead (the limit is nonlinear).
        """
        t = np.clip(self.gain * np.asarray(u_v, dtype=float), self.v_lo, self.v_hi)
        a = self.decay
        v = lfilter([1.0 - a], [1.0, -a], t, zi=[a * self.v])[0]
        dv = np.diff(np.concatenate([[self.v], v]))
        if np.max(np.abs(dv), initial=0.0) > self.max_step_v:
            v = np.array([self.step(x) for x in np.asarray(u_v, dtype=float).tolist()])
            return v
        if v.size:
            self.v = float(v[-1])
        return v
