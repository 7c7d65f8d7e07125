#!/usr/bin/env python3
"""Per-tick cost of each controller's step(), side by side with a trivial P controller.

Each controller is stepped on a recorded closed-loop trace of the design-model plant
(a 2.4 µm, 100 Hz sine), so that its branches are those of real tracking. Figures are
the best of several repeats (least disturbed by other load), in µs per tick; the machine
may be shared, so read them as indicative. The 50 kHz budget is 20 µs per tick.

    PYTHONPATH=. python scripts/bench_control.py [--ticks N] [--repeats R]
"""

from __future__ import annotations

import argparse
import math
import time

from piezo_hil.control.arc import ARC, ARCConfig, ARCFeedforward, DisturbanceFeedforward, Ref
from piezo_hil.control.harmonic import arc_displacement_harmonics, arc_time_harmonics
from piezo_hil.control.model_plant import ModelParams, ModelPlant
from piezo_hil.control.pid import PID, PController, PIDConfig
from piezo_hil.control.smc import SlidingModeFF, SMCConfig
from piezo_hil.control.trajectory_filter import TrajectoryFilter


def trace(c, n: int, fs: float) -> tuple[list[float], list[Ref]]:  # type: ignore[no-untyped-def]
    """Measured y and desired state from a closed-loop run of ``c`` on the model plant;
    replaying them through a fresh reset of ``c`` repeats exactly the same branches."""
    plant = ModelPlant(ModelParams(d0=0.05), noise_um=0.002, seed=1)
    y = plant.settle(0.0)
    c.reset(y, 0.0)
    w = 2 * math.pi * 100
    ys, refs = [], []
    for i in range(n):
        t = i / fs
        r = Ref(1.2 * (1 - math.cos(w * t)), 1.2 * w * math.sin(w * t), 1.2 * w * w * math.cos(w * t))
        ys.append(y)
        refs.append(r)
        y = plant.step(c.step(y, r, 1 / fs), 1 / fs)
    return ys, refs


def cost_us(ctrl, ys: list[float], refs: list[Ref], dt: float, repeats: int) -> float:  # type: ignore[no-untyped-def]
    best = math.inf
    step = ctrl.step
    for _ in range(repeats):
        ctrl.reset(ys[0], 0.0)
        t0 = time.perf_counter()
        for y, r in zip(ys, refs):
            step(y, r, dt)
        best = min(best, time.perf_counter() - t0)
    return best / len(ys) * 1e6


def loop_overhead_us(ys: list[float], refs: list[Ref], dt: float, repeats: int) -> float:
    def noop(y: float, r: Ref, dt: float) -> float:
        return 0.0
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for y, r in zip(ys, refs):
            noop(y, r, dt)
        best = min(best, time.perf_counter() - t0)
    return best / len(ys) * 1e6


class _Linear:
    def step(self, y_um: float) -> float:
        return y_um / 1.96


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=50_000)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    fs = 50_000.0
    dt = 1 / fs
    dahl_ff = None
    try:
        from piezo_hil.models.dahl import THESIS_PARAMS, DahlModel

        m = DahlModel(THESIS_PARAMS)
        m.reset_initialised(0.0)
        dahl_ff = m
    except ImportError:
        pass
    ctrls = {
        "P (trivial baseline)": PController(),
        "PID + notch": PID(PIDConfig()),
        "SMC + linear inverse": SlidingModeFF(SMCConfig()),
        "ARC, 4 parameters (ch. 3)": ARC(ARCConfig.thesis_ch3()),
        "ARC, 10 parameters (time harmonics 1,3,5)": arc_time_harmonics(100.0),
        "ARC, 6 parameters (displacement harmonic 1)": arc_displacement_harmonics(4.8),
        "ARC + linear FF": ARCFeedforward(ARCConfig.thesis_ch3(), DisturbanceFeedforward(_Linear(), 1.96)),
    }
    if dahl_ff is not None:
        ctrls["ARC + Dahl FF"] = ARCFeedforward(ARCConfig.thesis_ch3(), DisturbanceFeedforward.from_dahl(dahl_ff))
        m2 = DahlModel(THESIS_PARAMS)
        m2.reset_initialised(0.0)
        ctrls["SMC + Dahl inverse"] = SlidingModeFF(SMCConfig(), m2)
    filt = TrajectoryFilter()

    class FilterOnly:
        def reset(self, y0: float, u0: float) -> None:
            filt.reset(y0, 0.0, 0.0, 0.0)

        def step(self, y: float, r: Ref, dt: float) -> float:
            filt.step(r[0], r[1], r[2], dt)
            return 0.0

    ctrls["trajectory filter (eq. 3.24)"] = FilterOnly()
    ys, refs = trace(PController(), a.ticks, fs)
    base = loop_overhead_us(ys, refs, dt, a.repeats)
    print(f"per-tick cost of step(), best of {a.repeats} x {a.ticks} ticks (µs; shared machine: indicative)")
    print(f"{'controller':46s} {'µs/tick':>8s} {'x P':>6s}")
    p_cost = None
    for name, c in ctrls.items():
        ys, refs = trace(c, a.ticks, fs)
        us = cost_us(c, ys, refs, dt, a.repeats)
        p_cost = p_cost or us
        print(f"{name:46s} {us:8.2f} {us / p_cost:6.1f}")
    print(f"{'(empty loop + call overhead, included above)':46s} {base:8.2f}")
    print("goal: ARC with 10 parameters <= 10 µs per tick (half the 20 µs budget at 50 kHz)")


if __name__ == "__main__":
    main()
