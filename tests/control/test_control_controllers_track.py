"""Every controller tracks a 2.4 µm, 100 Hz sine on a simple plant, honours its limits,
and exposes its terms; ARC variants beat the PID baseline."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from piezo_hil.control.arc import ARC, ARCConfig, ARCFeedforward, DisturbanceFeedforward, Ref
from piezo_hil.control.harmonic import arc_displacement_harmonics, arc_time_harmonics
from piezo_hil.control.model_plant import ModelParams, ModelPlant
from piezo_hil.control.pid import PID, PController, PIDConfig
from piezo_hil.control.smc import SlidingModeFF, SMCConfig
from piezo_hil.control.trajectory_filter import TrajectoryFilter

P = ModelParams(b0=0.82, ku=0.8, tau_s=2.36e-3, d0=0.05)


class LinearInverse:
    """A stand-in feedforward model: u = y/g + a smooth 'hysteresis' term."""

    def __init__(self, g: float, bump: float = 0.0) -> None:
        self.g = g
        self.bump = bump

    def step(self, y_um: float) -> float:
        return y_um / self.g + self.bump * y_um * y_um


def hysteresis_like(t: float) -> float:
    # a disturbance shaped like a loop at the trajectory's frequency (outside the model class)
    return 0.08 * math.sin(2 * math.pi * 100 * t + 0.5) + 0.02 * math.sin(2 * math.pi * 300 * t)


def run(ctrl, fs: int, seconds: float = 0.2) -> tuple[float, float, list[float]]:  # type: ignore[no-untyped-def]
    dt = 1.0 / fs
    plant = ModelPlant(P, d_fn=hysteresis_like)
    y = plant.settle(0.0)
    ctrl.reset(y, 0.0)
    filt = TrajectoryFilter()
    filt.reset(y, 0.0, 0.0, 0.0)
    w = 2 * math.pi * 100
    es: list[float] = []
    us: list[float] = []
    for i in range(int(seconds * fs)):
        t = i * dt
        ref = filt.step(1.2 * (1 - math.cos(w * t)), 1.2 * w * math.sin(w * t), 1.2 * w * w * math.cos(w * t), dt)
        u = ctrl.step(y, ref, dt)
        es.append(y - ref[0])
        us.append(u)
        y = plant.step(u, dt)
    n2 = int(2 * fs / 100)
    l2 = math.sqrt(sum(e * e for e in es) / len(es))
    ef = max(abs(e) for e in es[-n2:])
    assert all(-2.0 <= u <= 10.0 for u in us)
    assert set(ctrl.terms) == set(ctrl.term_names)
    assert len(ctrl.theta) == len(ctrl.theta_names)
    return l2, ef, us


CONTROLLERS: dict[str, tuple[Callable[[], object], int, float]] = {
    # name: (factory, rate, e_F bound in µm)
    "arc": (lambda: ARC(ARCConfig.thesis_ch3()), 50_000, 0.01),
    "arc+ff": (lambda: ARCFeedforward(ARCConfig.thesis_ch3(), DisturbanceFeedforward(LinearInverse(0.8, 0.01), 0.8)),
               50_000, 0.01),
    "arc+time-harmonics": (lambda: arc_time_harmonics(100.0), 10_000, 0.005),
    "arc+displacement-harmonic": (lambda: arc_displacement_harmonics(4.8), 10_000, 0.03),
    "pid": (lambda: PID(PIDConfig()), 50_000, 0.5),
    "smc": (lambda: SlidingModeFF(SMCConfig(g_um_per_v=0.8), LinearInverse(0.8)), 50_000, 0.1),
}


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_controller_tracks(name: str) -> None:
    factory, fs, ef_bound = CONTROLLERS[name]
    l2, ef, _ = run(factory(), fs)
    assert ef < ef_bound, (name, l2, ef)


def test_arc_variants_beat_pid_by_five() -> None:
    l2_pid, _, _ = run(PID(PIDConfig()), 50_000)
    for name in ("arc", "arc+time-harmonics"):
        factory, fs, _ = CONTROLLERS[name]
        l2, _, _ = run(factory(), fs)
        assert 5 * l2 < l2_pid, (name, l2, l2_pid)


def test_time_harmonics_reduce_final_error_below_plain_arc() -> None:
    _, ef_arc, _ = run(ARC(ARCConfig.thesis_ch3().with_(k=8000.0, eps=1e10, d_max=500.0)), 10_000)
    _, ef_h, _ = run(arc_time_harmonics(100.0), 10_000)
    assert ef_h < 0.5 * ef_arc, (ef_h, ef_arc)


def test_p_controller_and_limits() -> None:
    c = PController(kp=100.0, u_min_v=-1.0, u_max_v=2.0)
    c.reset(0.0, 0.0)
    assert c.step(0.0, Ref(5.0), 1e-5) == 2.0
    assert c.step(0.0, Ref(-5.0), 1e-5) == -1.0


def test_pid_anti_windup_releases_the_limit_at_once() -> None:
    cfg = PIDConfig(kp=0.0, ki=1000.0, notches=(), u_min_v=-2.0, u_max_v=1.0)
    c = PID(cfg)
    c.reset(0.0, 0.0)
    dt = 1e-4
    for _ in range(10_000):                         # 1 s pushing into the limit
        u = c.step(0.0, Ref(10.0), dt)
    assert u == 1.0
    assert c.terms["ui"] <= 1.0 + 1e-9               # the integral did not wind up
    u = c.step(0.0, Ref(-0.001), dt)                # the error reverses: leaves the limit now
    assert u < 1.0


def test_notch_removes_its_frequency_and_passes_dc() -> None:
    from piezo_hil.control.pid import Notch

    dt = 1 / 50_000
    b0, b1, b2, a1, a2 = Notch(5600.0, 1000.0).coefficients(dt)
    z = complex(math.cos(2 * math.pi * 5600 * dt), math.sin(2 * math.pi * 5600 * dt))
    h = (b0 + b1 / z + b2 / z**2) / (1 + a1 / z + a2 / z**2)
    assert abs(h) < 1e-9
    assert abs((b0 + b1 + b2) / (1 + a1 + a2) - 1.0) < 1e-12
