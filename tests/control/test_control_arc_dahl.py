"""ARC + extended Dahl disturbance feedforward (§3.5): the real model plugs in and removes the loop."""

from __future__ import annotations

import math

import numpy as np

from piezo_hil.control.arc import ARC, ARCConfig, ARCFeedforward, DisturbanceFeedforward
from piezo_hil.control.model_plant import ModelParams, ModelPlant
from piezo_hil.control.trajectory_filter import TrajectoryFilter
from piezo_hil.models.dahl import THESIS_PARAMS, DahlModel

FS = 50_000
P = ModelParams(b0=0.82, ku=1.2, tau_s=2.36e-3)
AMP = 4.0   # µm: an 8 µm sine (the thesis's 10 µm needs more than +10 V with this plant's gain)


def reference(n: int) -> list[tuple[float, float, float]]:
    """An 8 µm, 100 Hz sine through the trajectory filter, as in §3.5.1."""
    w = 2 * math.pi * 100
    f = TrajectoryFilter()
    f.reset(0.0, 0.0, 0.0, 0.0)
    out = []
    for i in range(n):
        t = i / FS
        out.append(tuple(f.step(AMP * (1 - math.cos(w * t)), AMP * w * math.sin(w * t),
                                AMP * w * w * math.cos(w * t), 1 / FS)))
    return out


def plant_with_dahl_hysteresis(ref: list[tuple[float, float, float]]) -> ModelPlant:
    """g_t(u) = ku (u - u_h): the hysteresis a Dahl model predicts along the trajectory, in the plant."""
    truth = DahlModel(THESIS_PARAMS)
    truth.reset_initialised(0.0)
    uh = truth.hysteretic_v(np.array([r[0] for r in ref]))
    ku = P.ku

    def d_fn(t: float) -> float:
        i = min(int(round(t * FS)), len(uh) - 1)
        return -ku * float(uh[i])

    return ModelPlant(P, d_fn=d_fn)


def run(ctrl: ARC, ref: list[tuple[float, float, float]]) -> tuple[float, float]:
    plant = plant_with_dahl_hysteresis(ref)
    y = plant.settle(0.0)
    ctrl.reset(y, 0.0)
    es = []
    for r in ref:
        es.append(y - r[0])
        y = plant.step(ctrl.step(y, r, 1 / FS), 1 / FS)
    n_per = FS // 100
    return max(abs(e) for e in es[-n_per:]), math.sqrt(sum(e * e for e in es) / len(es))


def test_arc_with_dahl_feedforward_beats_arc_alone() -> None:
    ref = reference(20 * FS // 100)                     # 20 periods, as in §3.5.1
    cfg = ARCConfig.thesis_ch3().with_(theta_min=(0.9, 180.0, 220.0, -3000.0),
                                       theta_max=(2.4, 2400.0, 1670.0, 3000.0))
    ef_arc, _ = run(ARC(cfg), ref)
    model = DahlModel(THESIS_PARAMS)
    model.reset_initialised(0.0)                        # the state known from initialisation
    ff = DisturbanceFeedforward.from_dahl(model)
    ctrl = ARCFeedforward(cfg, ff)
    ef_ff, _ = run(ctrl, ref)
    assert "u_ff" in ctrl.terms and ctrl.terms["u_ff"] != 0.0
    assert ef_ff < 0.2 * ef_arc, (ef_ff, ef_arc)
    assert ef_ff < 0.016                                # µm: the thesis's 20th-period figure
