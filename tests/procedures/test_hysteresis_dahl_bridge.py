"""The chapter-2 procedures through a real Bridge and the emulated firmware, on a plant that is
itself a Dahl model (instead of the twin's Preisach physics). Whatever the procedures lose in
the HAL plumbing (codes, limits, blocks, the hold at the safe output) shows up here."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from firmware_sim.firmware.core import BridgeFirmware
from firmware_sim.firmware.device import FramedDevice
from firmware_sim.firmware.wrap import TwinBlockCodes, board_for_twin
from firmware_sim.twin import load_twin_params
from piezo_hil.hal import Bridge
from piezo_hil.hal.twin import DirectLink
from piezo_hil.identification.hysteresis import simulate_dahl_plant
from piezo_hil.models.dahl import THESIS_PARAMS, DahlModel, DahlParams
from piezo_hil.procedures.feedforward import FeedforwardConfig, run_feedforward
from piezo_hil.procedures.identify import IdentifyConfig, identify
from piezo_hil.procedures.initialise import InitConfig
from piezo_hil.procedures.validation import ValidationConfig, experiments, run_experiment

PLANT = DahlParams(k=1.961, sigma=0.356, h=THESIS_PARAMS.h, u0=-2.0, y0=-3.0)
INIT = InitConfig(rate_v_per_s=2.0, hold_s=0.5)
RATE = 2.0      # V/s: the plant is static, so sweep speed does not matter to it


class DahlPlantAdapter:
    """What the firmware drives (step / run_block / true_position_um), with a Dahl plant inside."""

    def __init__(self, board: Any, rate_hz: int, seed: int) -> None:
        self.board = board
        self.rate = rate_hz
        self.model = DahlModel(PLANT)
        self.model.reset_unknown(PLANT.y0 + 2.0)      # whatever the stage did before power-up
        self.rng = np.random.default_rng(seed)
        self.um0 = board.sensor_um0 + board.adc_v0 * board.sensor_um_per_v
        self.umlsb = board.adc_v_per_code * board.sensor_um_per_v
        self.cmax = (1 << board.adc_bits) - 1
        self.n = 0

    def run_block(self, dac_codes: np.ndarray) -> TwinBlockCodes:
        u = self.board.dac_v0 + np.asarray(dac_codes, dtype=float) * self.board.dac_v_per_code
        y = simulate_dahl_plant(PLANT, u, self.model)
        raw = np.rint((y + self.rng.normal(0.0, 0.0012, y.size) - self.um0) / self.umlsb)
        codes = np.clip(raw, 0, self.cmax)
        self.n += u.size
        return TwinBlockCodes(codes.astype(np.int64), (raw != codes), y.astype(np.float32))

    def step(self, dac_code: int) -> tuple[int, bool]:
        b = self.run_block(np.array([dac_code]))
        return int(b.adc_codes[0]), bool(b.saturated[0])

    @property
    def true_position_um(self) -> float:
        return self.model.y_um

    @property
    def time_s(self) -> float:
        return self.n / self.rate


def dahl_bridge(seed: int = 1) -> Bridge:
    board = board_for_twin(load_twin_params("p753_e501"), seed)
    core = BridgeFirmware(board, lambda rate: DahlPlantAdapter(board, rate, seed))
    return Bridge(DirectLink(FramedDevice(core)), "dahl-plant://test")


@pytest.fixture(scope="module")
def identified() -> Any:
    bridge = dahl_bridge()
    return bridge, identify(bridge, IdentifyConfig(rate_v_per_s=RATE, init=INIT))


def test_dahl_bridge_identification_recovers_the_plant(identified: Any) -> None:
    _, res = identified
    p = res.fit.params
    assert p.k == pytest.approx(PLANT.k, rel=0.01) and p.sigma == pytest.approx(PLANT.sigma, rel=0.01)
    assert p.h[0] == pytest.approx(PLANT.h[0], rel=0.01)
    assert p.u0 == pytest.approx(-2.0, abs=0.01) and p.y0 == pytest.approx(-3.0, abs=0.01)
    assert res.init is not None and res.init.saturated_samples > 0     # the sensor's 12 µm end
    assert res.fit.hysteresis_before_pct > 10.0 and res.fit.hysteresis_after_pct < 0.3


def test_dahl_bridge_validation_below_one_percent(identified: Any) -> None:
    bridge, res = identified
    v = run_experiment(bridge, res.fit.params, experiments()["decreasing-amplitude"],
                       ValidationConfig(rate_v_per_s=RATE, init=INIT))
    assert v.before_pct > 10.0 and v.after_pct < 1.0 and v.after_um < 0.05


def test_dahl_bridge_feedforward_within_the_thesis_figures(identified: Any) -> None:
    bridge, res = identified
    cfg = FeedforwardConfig(init=INIT)
    ff = run_feedforward(bridge, res.fit.params, 4.0, initialise=True, config=cfg)
    assert ff.max_error_um < 0.05 and abs(ff.slope - 1) < 0.005      # thesis at 2 µm/s: 0.235 µm (its stage creeps)
    no = run_feedforward(bridge, res.fit.params, 4.0, initialise=False, config=cfg)
    assert no.max_error_um > 0.2                                      # §2.6: initialisation matters
