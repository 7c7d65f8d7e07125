"""Identification from the twin's major loop alone predicts its first-order reversal curves (§2.5).

The thesis's stage is Dahl-like: the extended Dahl model fitted to its outer loop compensated
first-order reversals from both branches to 0.13 µm and an 8th-order decreasing-amplitude
sequence to 0.12 µm (< 1 % of range). The twin's hysteresis is a Preisach operator (another model
class) calibrated to reproduce that; this checks it end to end on the twin's physics, measured
through its ADC with creep and noise: major loop at 0.1 V/s after the full-loop initialisation,
varpro fit, then each experiment compensated with u - u_h(y).

The twin runs at 1 kHz (its discretisation is exact at any rate; 0.1 V/s ramps excite nothing
near the modes) and the record is averaged over 50 samples (5 mV of input) before the fit and the
evaluation, as a bench's data recorder would decimate, so the whole module takes a few seconds.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from firmware_sim import experiments as ex
from firmware_sim.twin import Twin
from piezo_hil.identification.hysteresis import fit_varpro, outer_loop
from piezo_hil.models.dahl import DahlModel, DahlParams
from piezo_hil.procedures._session import Played
from piezo_hil.procedures.validation import ValidationConfig, _evaluate, experiments

FS_HZ = 1_000.0
AVERAGE = 50


def _averaged(r: ex.Record) -> Played:
    n = r.u_v.size // AVERAGE * AVERAGE

    def f(a: np.ndarray) -> np.ndarray:
        return a[:n].reshape(-1, AVERAGE).mean(axis=1)

    return Played(f(r.t_s), f(r.u_v), f(r.y_um), f(r.true_um), 0)


@pytest.fixture(scope="module")
def identified() -> tuple[Twin, float, DahlParams]:
    tw = Twin("p753_e501", FS_HZ, seed=11)
    init = ex.initialise(tw)
    y_bottom = float(init.y_um[-int(5 * FS_HZ):].mean())
    initialised = copy.deepcopy(tw)
    up, down = (_averaged(r) for r in ex.major_loop(tw))
    loop = outer_loop(np.r_[up.t_s, down.t_s], np.r_[up.u_v, down.u_v], np.r_[up.y_um, down.y_um])
    return initialised, y_bottom, fit_varpro(loop).params


@pytest.mark.parametrize("name", ["first-order-ascending", "first-order-descending", "decreasing-amplitude"])
def test_twin_reversals_are_compensated_by_the_outer_loop_model(identified, name: str) -> None:
    initialised, y_bottom, params = identified
    exp = experiments()[name]
    tw = copy.deepcopy(initialised)  # each experiment starts from the initialised state
    p = _averaged(ex.run(tw, ex.ramp_path(list(exp.levels_v), ex.RATE, FS_HZ, exp.start_v)))
    model = DahlModel(params)
    model.reset_initialised(y_bottom)
    res = _evaluate(exp, p, model.hysteretic_v(p.y_um), ValidationConfig(), None)
    assert 12.0 < res.before_pct < 16.0        # the twin's ~14 % loop (target 2)
    assert res.after_pct < 1.0                 # thesis: 0.13 µm / 0.12 µm of 14 µm (§2.5)
