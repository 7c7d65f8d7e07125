"""The firmware's view of the twin: converter codes as the board's wire codes.

The twin's ADC gives signed (two's-complement) codes; the board sends them offset-binary
(0 .. 2^bits - 1) so both converters read the same way on the wire (docs/protocol.md §3).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .core import BoardSpec


def board_for_twin(params: Any, seed: int, **overrides: Any) -> BoardSpec:
    """The board that carries this twin: converters and calibration straight from its parameters."""
    from firmware_sim.twin import Twin
    cal = Twin(params, sample_rate_hz=50_000, seed=seed).calibration
    spec: dict[str, Any] = dict(
        vendor="piezo-hil", model=f"twin-{params.name}"[:16], serial=f"SIM{seed:013d}"[:16],
        dac_bits=cal.dac_bits, dac_v0=cal.dac_v_min, dac_v_per_code=cal.dac_lsb_v,
        adc_bits=cal.adc_bits, adc_v0=cal.adc_v_min, adc_v_per_code=cal.adc_lsb_v,
        sensor_um0=0.0, sensor_um_per_v=cal.sensor_um_per_v, max_rate_hz=100_000, min_rate_hz=1_000)
    spec.update(overrides)
    return BoardSpec(**spec)


class TwinBlockCodes:
    __slots__ = ("adc_codes", "saturated", "true_um")

    def __init__(self, adc: np.ndarray, sat: np.ndarray, true_um: np.ndarray) -> None:
        self.adc_codes = adc
        self.saturated = sat
        self.true_um = true_um


class TwinAdapter:
    """A Twin whose ADC codes are offset-binary; same ``step``/``run_block``/``true_position_um``."""

    def __init__(self, params: Any, sample_rate_hz: int, seed: int) -> None:
        from firmware_sim.twin import Twin
        self.twin = Twin(params, sample_rate_hz=sample_rate_hz, seed=seed)
        self._off = -self.twin.calibration.adc_code_min
        self._step = self.twin.step

    def step(self, dac_code: int) -> tuple[int, bool]:
        code, sat = self._step(dac_code)
        return code + self._off, sat

    def run_block(self, dac_codes: np.ndarray) -> TwinBlockCodes:
        b = self.twin.run_block(dac_codes)
        return TwinBlockCodes(b.adc_codes + self._off, b.saturated, b.true_um)

    @property
    def true_position_um(self) -> float:
        return self.twin.true_position_um

    @property
    def time_s(self) -> float:
        return self.twin.time_s
