"""Capacitive sensor electronics and the ADC.

    ṡ = (y - s)/τ_s,  τ_s = 1/(2π f_s)                  first-order electronics (in ``lti``)
    m[k] = (1 - φ)·s[k - n] + φ·s[k - n - 1]            delay D = delay_s·f_sample = n + φ samples
    v[k] = (m[k] + e[k]) / κ,   e[k] ~ N(0, σ²)          κ µm/V; σ in nm (±3.6 nm read as ±3σ)
    code = round((v - v_min)/LSB) - 2**(bits-1)          signed; clipped, with a saturation flag

The fractional part of the delay is linear interpolation between samples. Noise is drawn in
fixed chunks of ``NOISE_CHUNK`` samples, chunk i from the seed sequence (seed, i), so sample k's
noise depends only on (seed, k): one-at-a-time and block runs see the same sequence.
"""

from __future__ import annotations

import numpy as np

from firmware_sim.params import AdcParams

NOISE_SHIFT = 16
NOISE_CHUNK = 1 << NOISE_SHIFT
NOISE_MASK = NOISE_CHUNK - 1
# Sample-by-sample stepping draws the next chunk ahead in pieces of this many samples, one
# piece every NOISE_PIECE samples, so no single sample pays for a whole chunk (a few ms). The
# pieces concatenate to exactly noise_chunk(): the generator's stream does not depend on the
# batch sizes it is drawn in.
NOISE_PIECE = 256
NOISE_PIECE_MASK = NOISE_PIECE - 1


def noise_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of chunk ``index`` (seed sequence (seed, index))."""
    return np.random.default_rng([seed, index])


def noise_chunk(seed: int, index: int, sigma: float) -> np.ndarray:
    """Gaussian noise (same unit as sigma) for samples index·NOISE_CHUNK ... +NOISE_CHUNK-1."""
    return noise_rng(seed, index).standard_normal(NOISE_CHUNK) * sigma


def noise_block(seed: int, start: int, count: int, sigma: float,
                cache: dict[int, np.ndarray] | None = None) -> np.ndarray:
    """Noise of samples start .. start+count-1; ``cache`` keeps recently drawn chunks."""
    if count <= 0:
        return np.zeros(0)
    first, last = start // NOISE_CHUNK, (start + count - 1) // NOISE_CHUNK
    parts = []
    for i in range(first, last + 1):
        chunk = cache.get(i) if cache is not None else None
        if chunk is None:
            chunk = noise_chunk(seed, i, sigma)
            if cache is not None:
                if len(cache) >= 4:
                    del cache[min(cache)]
                cache[i] = chunk
        parts.append(chunk)
    allv = parts[0] if len(parts) == 1 else np.concatenate(parts)
    off = start - first * NOISE_CHUNK
    return allv[off:off + count]


class Adc:
    """Signed N-bit converter over [v_min, v_max)."""

    def __init__(self, bits: int, v_min: float, v_max: float) -> None:
        self.bits = bits
        self.v_min = v_min
        self.v_max = v_max
        self.lsb_v = (v_max - v_min) / (1 << bits)
        self.code_min = -(1 << (bits - 1))
        self.code_max = (1 << (bits - 1)) - 1
        self._inv_lsb = 1.0 / self.lsb_v

    @classmethod
    def from_params(cls, p: AdcParams) -> Adc:
        return cls(p.bits, p.v_min, p.v_max)

    def volts(self, code: int) -> float:
        return self.v_min + (code - self.code_min) * self.lsb_v

    def convert(self, v: float) -> tuple[int, bool]:
        """Code of v (V) and whether the converter saturated (code clipped)."""
        c = round((v - self.v_min) / self.lsb_v) + self.code_min
        if c > self.code_max:
            return self.code_max, True
        if c < self.code_min:
            return self.code_min, True
        return c, False

    def convert_block(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = np.rint((v - self.v_min) / self.lsb_v) + self.code_min
        sat = (c > self.code_max) | (c < self.code_min)
        return np.clip(c, self.code_min, self.code_max).astype(np.int64), sat
