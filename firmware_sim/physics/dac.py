"""DAC: an N-bit straight-binary converter over [v_min, v_max) (V, amplifier input)."""

from __future__ import annotations

from firmware_sim.params import DacParams


class Dac:
    """u = v_min + code·LSB, LSB = (v_max - v_min)/2**bits; codes 0 .. 2**bits - 1."""

    def __init__(self, bits: int, v_min: float, v_max: float) -> None:
        self.bits = bits
        self.v_min = v_min
        self.v_max = v_max
        self.lsb_v = (v_max - v_min) / (1 << bits)
        self.code_max = (1 << bits) - 1

    @classmethod
    def from_params(cls, p: DacParams) -> Dac:
        return cls(p.bits, p.v_min, p.v_max)

    def volts(self, code: int) -> float:
        """Output voltage (V) of a code; out-of-range codes are refused."""
        if not 0 <= code <= self.code_max:
            raise ValueError(f"DAC code {code} outside 0..{self.code_max}")
        return self.v_min + code * self.lsb_v

    def code(self, u_v: float) -> int:
        """Nearest code to u_v (V), clipped to the converter's range."""
        c = round((u_v - self.v_min) / self.lsb_v)
        return 0 if c < 0 else self.code_max if c > self.code_max else int(c)
