"""Amplifier (E-501/E-505 class): gain, output rails, first-order bandwidth, current limit.

Continuous model, with u the DAC voltage held over one sample (ZOH):

    dV/dt = (clamp(G·u, V_lo, V_hi) - V) / τ_a,   τ_a = 1/(2π f_a)
    |dV/dt| <= I_max / C                           (current into the actuator capacitance)

The linear part is discretised exactly (V <- a·V + (1 - a)·target, a = exp(-dt/τ_a)); the
slew limit is applied to the per-sample change (|ΔV| <= dt·I_max/C), which is exact whenever
the limit is either inactive or active for the whole sample. The scalar update is written in
the same operation order as ``scipy.signal.lfilter``'s first-order section, so ``step`` and
``step_block`` give identical results.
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
        self.one_minus_decay = 1.0 - self.decay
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
        w = self.one_minus_decay * t + self.decay * v
        m = self.max_step_v
        if w - v > m:
            w = v + m
        elif w - v < -m:
            w = v - m
        self.v = w
        return w

    def step_block(self, u_v: np.ndarray) -> np.ndarray:
        """``step`` over an array of held inputs; returns the output at the end of each sample.

        The linear part runs as one first-order filter up to the first sample where the current
        limit would act; from there on the block runs sample by sample (the limit is nonlinear).
        """
        u = np.asarray(u_v, dtype=float)
        t = np.clip(self.gain * u, self.v_lo, self.v_hi)
        a = self.decay
        v = lfilter([self.one_minus_decay], [1.0, -a], t, zi=[a * self.v])[0]
        dv = np.diff(np.concatenate([[self.v], v]))
        over = np.flatnonzero(np.abs(dv) > self.max_step_v)
        if over.size:
            k = int(over[0])
            if k:
                self.v = float(v[k - 1])
            v[k:] = [self.step(x) for x in u[k:].tolist()]
        elif v.size:
            self.v = float(v[-1])
        return v
