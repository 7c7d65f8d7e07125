"""The chapter-2 chain on a plant that is itself the thesis's Dahl model (no bridge, no twin).

    PYTHONPATH=. python scripts/hysteresis_on_dahl_plant.py [--noise-um 0.0012]

Identifies from the plant's major loop (-2 → 7 → -2 V at 0.1 V/s, 20 Hz samples,
Gaussian sensor noise), then prints the §2.5 residuals and the §2.6 feedforward
errors. It shows what identification and compensation reach when the plant is
Dahl-shaped, to set beside scripts/hysteresis_on_twin.py.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from piezo_hil.identification.hysteresis import fit_varpro, outer_loop, simulate_dahl_plant
from piezo_hil.models.dahl import THESIS_PARAMS, DahlModel, DahlParams, UnknownStateWarning
from piezo_hil.procedures._session import Played, through
from piezo_hil.procedures.feedforward import _metrics, triangle_um
from piezo_hil.procedures.validation import ValidationConfig, _evaluate, experiments

PLANT = DahlParams(k=1.961, sigma=0.356, h=THESIS_PARAMS.h, u0=-2.0, y0=-3.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise-um", type=float, default=0.0012)
    a = ap.parse_args()
    rng = np.random.default_rng(1)
    fs = 20

    def run(u: np.ndarray, plant: DahlModel) -> Played:
        yt = simulate_dahl_plant(PLANT, u, plant)
        return Played(np.arange(u.size) / fs, u, yt + rng.normal(0, a.noise_um, u.size), yt, 0)

    plant = DahlModel(PLANT)
    plant.reset_initialised()
    p = run(np.r_[-2.0, through([7.0, -2.0], -2.0, 0.1, fs)], plant)
    fit = fit_varpro(outer_loop(p.t_s, p.u_v, p.y_um))
    print(f"Dahl plant (thesis parameters, origin -2 V / -3 µm), noise {a.noise_um * 1e3:g} nm rms")
    print("  " + fit.summary())
    for name, exp in experiments().items():
        plant = DahlModel(PLANT)
        plant.reset_initialised()
        model = DahlModel(fit.params)
        if exp.history_v:
            run(through(list(exp.history_v), -2.0, 0.1, fs), plant)
        q = run(through(list(exp.levels_v), exp.start_v, 0.1, fs), plant)
        if exp.initialise:
            model.reset_initialised(PLANT.y0)
        else:
            model.reset_unknown(float(q.y_um[0]))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UnknownStateWarning)
            res = _evaluate(exp, q, model.hysteretic_v(q.y_um), ValidationConfig(), None)
        print("  " + res.summary())
    for speed in (0.2, 2.0, 40.0):
        rate = 20 if speed < 1 else (200 if speed < 10 else 2000)
        plant = DahlModel(PLANT)
        plant.reset_initialised()
        yd = np.r_[PLANT.y0, triangle_um(PLANT.y0, 10.0, speed, 4, rate)]
        ff = DahlModel(fit.params)
        ff.reset_initialised(PLANT.y0)
        u = ff.feedforward_trajectory_v(yd)
        y = simulate_dahl_plant(PLANT, u, plant) + rng.normal(0, a.noise_um, u.size)
        print("  " + _metrics(speed, True, np.arange(u.size) / rate, yd, u, y, None, fit.params.y0, 10.0, 0).summary())


if __name__ == "__main__":
    main()
