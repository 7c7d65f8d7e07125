"""End to end on a plant that is itself a Dahl model: identify from its major loop, then the §2.5
experiments and the §2.6 feedforward reach the thesis's figures. This separates what the
identification and compensation can do from how Dahl-like a given plant (the twin, a bench) is."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.identification.hysteresis import fit_varpro, outer_loop, simulate_dahl_plant
from piezo_hil.models.dahl import THESIS_PARAMS, DahlModel, DahlParams
from piezo_hil.procedures._session import Played, through
from piezo_hil.procedures.feedforward import _metrics, triangle_um
from piezo_hil.procedures.validation import ValidationConfig, _evaluate, experiments

PLANT = DahlParams(k=1.961, sigma=0.356, h=THESIS_PARAMS.h, u0=-2.0, y0=-3.0)   # the thesis's stage, -2 V at -3 µm
RATE_HZ = 20
NOISE_UM = 0.0012          # the twin's sensor noise (±3.6 nm as ±3σ)


def measure(u: np.ndarray, plant: DahlModel, rng: np.random.Generator) -> Played:
    y_true = simulate_dahl_plant(PLANT, u, plant)
    return Played(np.arange(u.size) / RATE_HZ, u, y_true + rng.normal(0, NOISE_UM, u.size), y_true, 0)


@pytest.fixture(scope="module")
def fitted() -> DahlParams:
    rng = np.random.default_rng(5)
    plant = DahlModel(PLANT)
    plant.reset_initialised()
    u = np.r_[-2.0, through([7.0, -2.0], -2.0, 0.1, RATE_HZ)]
    p = measure(u, plant, rng)
    return fit_varpro(outer_loop(p.t_s, p.u_v, p.y_um)).params


@pytest.mark.parametrize("name", ["first-order-ascending", "first-order-descending", "decreasing-amplitude",
                                  "minor-loops"])
def test_dahl_plant_validation_reaches_the_thesis_residue(fitted: DahlParams, name: str) -> None:
    exp = experiments()[name]
    rng = np.random.default_rng(7)
    plant = DahlModel(PLANT)
    plant.reset_initialised()
    p = measure(through(list(exp.levels_v), exp.start_v, 0.1, RATE_HZ), plant, rng)
    model = DahlModel(fitted)
    model.reset_initialised(PLANT.y0)
    res = _evaluate(exp, p, model.hysteretic_v(p.y_um), ValidationConfig(), None)
    assert res.before_pct > 10.0
    assert res.after_um < 0.05 and res.after_pct < 1.0           # thesis: 0.12-0.13 µm on its stage
    assert res.linearity_um < 0.05


def test_dahl_plant_unmatched_initial_conditions_leave_a_bounded_offset(fitted: DahlParams) -> None:
    exp = experiments()["unmatched"]
    rng = np.random.default_rng(8)
    plant = DahlModel(PLANT)
    plant.reset_initialised()
    measure(through(list(exp.history_v), -2.0, 0.1, RATE_HZ), plant, rng)   # a past the model is not told
    p = measure(through(list(exp.levels_v), exp.start_v, 0.1, RATE_HZ), plant, rng)
    model = DahlModel(fitted)
    model.reset_unknown(float(p.y_um[0]))
    with pytest.warns(UserWarning):
        u_h = model.hysteretic_v(p.y_um)
    res = _evaluate(exp, p, u_h, ValidationConfig(), None)
    assert res.after_pct > 2.0                                    # wrong until both extremes are visited
    assert res.after_um < res.before_um                           # and bounded by the loop (§2.5.4)
    # once the run passes above everything in the unknown past, only a constant offset is left
    tail = slice(int(np.argmax(p.u_v)), None)
    v = p.u_v[tail] - u_h[tail]
    late = p.y_um[tail] - fitted.k * (v - fitted.u0) - fitted.y0
    early = p.y_um[: tail.start] - fitted.k * (p.u_v[: tail.start] - u_h[: tail.start] - fitted.u0) - fitted.y0
    assert np.ptp(early) > 0.2
    assert np.ptp(late) < 0.05                                    # offset constant to 50 nm


@pytest.mark.parametrize("speed", [0.2, 2.0])
def test_dahl_plant_open_loop_feedforward_tracks_the_triangle(fitted: DahlParams, speed: float) -> None:
    rate = 20 if speed < 1 else 200
    plant = DahlModel(PLANT)
    plant.reset_initialised()
    yd = np.r_[PLANT.y0, triangle_um(PLANT.y0, 10.0, speed, 4, rate)]
    ff = DahlModel(fitted)
    ff.reset_initialised(PLANT.y0)
    u = ff.feedforward_trajectory_v(yd)
    y = simulate_dahl_plant(PLANT, u, plant)
    res = _metrics(speed, True, np.arange(u.size) / rate, yd, u, y, None, fitted.y0, 10.0, 0)
    assert res.max_error_um < 0.02                                # thesis: < 0.11 µm at 0.2 µm/s on its stage
    assert abs(res.slope - 1) < 2e-3 and abs(res.offset_um) < 0.01
