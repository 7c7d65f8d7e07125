"""Theorem 3.2 on a plant inside the model class (Delta = 0), and the ARC's limits."""

from __future__ import annotations

import math

import pytest

from piezo_hil.control.arc import ARC, ARCConfig, Ref
from piezo_hil.control.model_plant import ModelParams, ModelPlant
from piezo_hil.errors import ConfigError

PLANT = ModelParams(b0=0.8, ku=0.9, tau_s=2e-3, d0=0.05)


def tight_config(k: float, eps: float) -> ARCConfig:
    th = PLANT.theta
    lo = tuple(0.7 * t for t in th[:3]) + (th[3] - 100.0,)
    hi = tuple(1.3 * t for t in th[:3]) + (th[3] + 100.0,)
    th0 = (1.2 * th[0], 0.8 * th[1], 1.2 * th[2], 0.0)
    return ARCConfig(theta0=th0, theta_min=lo, theta_max=hi, gamma=(8.0, 8e5, 8e5, 1e6),
                     k=k, eps=eps, d_max=0.0, u_min_v=-20.0, u_max_v=20.0)


def slow_ref(t: float) -> Ref:
    w = 2 * math.pi * 2.0
    return Ref(1.0 * (1 - math.cos(w * t)), 1.0 * w * math.sin(w * t))


@pytest.mark.parametrize("e0", [1.0, -0.8])
def test_theorem_3_2_transient_bound_holds(e0: float) -> None:
    k, eps, dt = 2000.0, 10.0, 1e-6
    cfg = tight_config(k, eps)
    theta = PLANT.theta
    plant = ModelPlant(PLANT)
    y = plant.settle(0.0) + 0.0
    # start the stage e0 away from the desired trajectory
    u0 = e0 / (PLANT.ku) - PLANT.d0 / PLANT.ku
    y = plant.settle(u0)
    ctrl = ARC(cfg)
    ctrl.reset(y, u0)
    e_init = y - slow_ref(0.0)[0]
    assert abs(e_init - e0) < 1e-9
    rate = 2.0 * k / theta[0]
    worst_ratio = 0.0
    c1_worst = -math.inf
    for i in range(20_000):
        t = i * dt
        ref = slow_ref(t)
        e = y - ref[0]
        bound = math.exp(-rate * t) * e_init ** 2 + eps / k * (1.0 - math.exp(-rate * t))   # eq. 3.16
        if i > 0:
            worst_ratio = max(worst_ratio, e * e / bound)
        th_hat = ctrl.theta
        phi = (-ref[1], -y, ctrl.u_v, 1.0)
        u = ctrl.step(y, ref, dt)
        vs2 = ctrl.terms["vs2"]
        # constraint C1 (eq. 3.13) with the h the controller computed from the bounds
        c1 = e * (-sum(p * (a - b) for p, a, b in zip(phi, th_hat, theta)) + vs2)
        c1_worst = max(c1_worst, c1)
        y = plant.step(u, dt)
    assert worst_ratio <= 1.0
    assert c1_worst <= eps


def test_asymptotic_tracking_with_parametric_uncertainty_only() -> None:
    """Part B: Delta = 0 -> e -> 0, on Table 3.1's trajectory at 50 kHz with the thesis's settings."""
    dt = 2e-5
    plant = ModelPlant(PLANT)
    y = plant.settle(0.0)
    ctrl = ARC(ARCConfig.thesis_ch3())
    ctrl.reset(y, 0.0)
    w = 2 * math.pi * 100.0
    window_max: list[float] = []
    cur = 0.0
    for i in range(50_000):                       # 1 s
        t = i * dt
        ref = Ref(1.2 * (1 - math.cos(w * t)), 1.2 * w * math.sin(w * t))
        e = y - ref[0]
        cur = max(cur, abs(e))
        if (i + 1) % 10_000 == 0:                 # every 0.2 s
            window_max.append(cur)
            cur = 0.0
        y = plant.step(ctrl.step(y, ref, dt), dt)
        assert all(a <= t_ <= b for a, t_, b in zip(ARCConfig.thesis_ch3().theta_min, ctrl.theta,
                                                     ARCConfig.thesis_ch3().theta_max))
    # the error keeps shrinking and ends far below the sensor noise of the bench (3.6 nm)
    assert window_max[-1] < 1e-4                  # µm: 0.1 nm
    assert window_max[-1] < 0.01 * window_max[0]
    # monotone decrease until floating-point rounding (1e-9 µm) is reached
    assert all(b <= a * 1.05 or b < 1e-9 for a, b in zip(window_max, window_max[1:]))


def test_output_limits_and_anti_windup() -> None:
    dt = 2e-5
    cfg = ARCConfig.thesis_ch3(u_min_v=-0.5, u_max_v=1.0)
    plant = ModelPlant(PLANT)
    y = plant.settle(0.0)
    ctrl = ARC(cfg)
    ctrl.reset(y, 0.0)
    us: list[float] = []
    frozen_ok = True
    theta_at_sat: tuple[float, ...] | None = None
    for i in range(15_000):
        t = i * dt
        yd = 3.0 if t < 0.1 else (0.3 if t < 0.2 else -2.0)       # 3 µm and -2 µm are out of reach
        th_before = ctrl.theta
        u = ctrl.step(y, Ref(yd, 0.0), dt)
        us.append(u)
        if ctrl.saturated and ctrl.terms["v"] * ctrl.terms["sat"] > 0:
            if ctrl.theta != th_before:
                frozen_ok = False
            theta_at_sat = ctrl.theta
        y = plant.step(u, dt)
        if 0.1 + 2e-3 < t < 0.2:
            assert abs(y - yd) < 0.05, f"no recovery from the upper limit at t={t}"
    assert max(us) == 1.0 and min(us) == -0.5
    assert all(-0.5 <= u <= 1.0 for u in us)
    assert frozen_ok and theta_at_sat is not None


def test_arc_config_is_validated() -> None:
    cfg = ARCConfig.thesis_ch3()
    with pytest.raises(ConfigError, match="theta0\\[1\\]"):
        cfg.with_(theta0=(1.6, 5000.0, 600.0, 0.0))
    with pytest.raises(ConfigError, match="gamma has 3"):
        cfg.with_(gamma=(1.0, 1.0, 1.0))
    with pytest.raises(ConfigError, match="eps"):
        cfg.with_(eps=0.0)
    with pytest.raises(ConfigError, match="parameters"):
        ARC(ARCConfig.thesis_ch4())                # 10 parameters but no basis
