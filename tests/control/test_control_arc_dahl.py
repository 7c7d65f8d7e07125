"""ARC + extended Dahl disturbance feedforward (§3.5): the real model plugs in and removes the loop."""

from __future__ import annotations

import math

import numpy as np

from piezo_hil.control.arc import ARC, ARCConfig, ARCFeedforward, DisturbanceFeedforward, StageDynamicsInverse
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


def hysteresis_output(ref: list[tuple[float, float, float]]) -> np.ndarray:
    """g_d that produces y_d through eq. 3.1's dynamics: g + b0 τ ġ = y_d + τ ẏ_d (exact ODE, Euler
    at 50 kHz is accurate to < 1 nm here)."""
    tau, b0 = P.tau_s, P.b0
    g = ref[0][0]
    out = []
    for r in ref:
        out.append(g)
        g += (r[0] + tau * r[1] - g) / (b0 * tau) / FS
    return np.array(out)


def test_feedforward_driven_at_the_hysteresis_output() -> None:
    """Hysteresis acting on g_t, before the dynamics (eq. 3.1): driving the Dahl model at
    g_d = H⁻¹ y_d (StageDynamicsInverse) cancels it; driving it at y_d leaves a residue."""
    ref = reference(20 * FS // 100)
    truth = DahlModel(THESIS_PARAMS)
    truth.reset_initialised(0.0)
    uh = truth.hysteretic_v(hysteresis_output(ref))

    def d_fn(t: float) -> float:
        return -P.ku * float(uh[min(int(round(t * FS)), len(uh) - 1)])

    cfg = ARCConfig.thesis_ch3().with_(theta_min=(0.9, 180.0, 220.0, -3000.0),
                                       theta_max=(2.4, 2400.0, 1670.0, 3000.0))

    def ef(dyn: StageDynamicsInverse | None) -> float:
        model = DahlModel(THESIS_PARAMS)
        model.reset_initialised(0.0)
        ctrl = ARCFeedforward(cfg, DisturbanceFeedforward.from_dahl(model), dynamics=dyn)
        plant = ModelPlant(P, d_fn=d_fn)
        y = plant.settle(0.0)
        ctrl.reset(y, 0.0)
        es = []
        for r in ref:
            es.append(y - r[0])
            y = plant.step(ctrl.step(y, r, 1 / FS), 1 / FS)
        return max(abs(e) for e in es[-FS // 100:])

    # eq. 3.1 is the step fit with τ1 = 0, a = b0, no delay
    e_none, e_inv = ef(None), ef(StageDynamicsInverse(P.b0, 0.0, P.tau_s, 0.0))
    assert e_inv < 0.2 * e_none, (e_inv, e_none)
    assert e_inv < 0.002                                 # µm


def test_dynamics_inverse_matches_its_transfer_function() -> None:
    """On a sine, g_d has the gain and phase of (1 + td s)(1 + τ1 s)(1 + τ2 s)/(1 + c s)."""
    a, t1, t2, td = 0.82, 1.5e-4, 2.4e-3, 1e-4
    inv = StageDynamicsInverse(a, t1, t2, td)
    w = 2 * math.pi * 100.0
    inv.reset(0.0)
    t = np.arange(0, 0.1, 1 / FS)
    g = np.array([inv.step(math.sin(w * x), w * math.cos(w * x), -w * w * math.sin(w * x), 1 / FS) for x in t])
    s = 1j * w
    c = a * t2 + (1 - a) * t1
    num = 1 + (td + t1 + t2) * s + (t1 * t2 + td * (t1 + t2)) * s * s
    want = num / (1 + c * s)
    tail = t > 0.05                                       # after the lag's transient (c = 2 ms)
    basis = np.c_[np.sin(w * t[tail]), np.cos(w * t[tail])]
    cs, cc = np.linalg.lstsq(basis, g[tail], rcond=None)[0]
    got = complex(cs, cc)                                 # sin → Re, cos → Im of the phasor
    assert abs(got - want) < 0.01 * abs(want), (got, want)


def test_dynamics_inverse_rejects_bad_times() -> None:
    import pytest

    from piezo_hil.errors import ConfigError

    with pytest.raises(ConfigError, match="tau2_s"):
        StageDynamicsInverse(0.8, 1e-4, -1.0, 0.0)
    with pytest.raises(ConfigError, match="fast_fraction"):
        StageDynamicsInverse(1.5, 1e-4, 1e-3, 0.0)
