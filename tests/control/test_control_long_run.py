"""100 s at 10 kHz with the 10-parameter ARC of chapter 4: bounded estimates, no drift of the error."""

from __future__ import annotations

import math

from piezo_hil.control.harmonic import arc_time_harmonics
from piezo_hil.control.model_plant import ModelParams, ModelPlant


def test_hundred_seconds_at_10khz_stays_bounded_without_drift() -> None:
    fs, f = 10_000, 100.0
    dt = 1.0 / fs
    n_per = int(fs / f)
    w = 2 * math.pi * f
    # one period of the 2.4 µm, 100 Hz reference of §4.5.2, indexed cyclically (exactly periodic)
    yd = [1.2 * (1 - math.cos(w * i * dt)) for i in range(n_per)]
    ydd = [1.2 * w * math.sin(w * i * dt) for i in range(n_per)]
    # inside the model class, plus a periodic disturbance the harmonics can learn and sensor noise
    plant = ModelPlant(ModelParams(b0=0.82, ku=0.8, tau_s=2.36e-3, d0=0.05),
                       d_fn=lambda t: 0.04 * math.sin(w * t) + 0.01 * math.cos(3 * w * t),
                       noise_um=0.002, seed=3)
    y = plant.settle(0.0)
    ctrl = arc_time_harmonics(f)
    assert len(ctrl.theta) == 10
    ctrl.reset(y, 0.0)
    lo, hi = list(ctrl.cfg.theta_min), list(ctrl.cfg.theta_max)
    th_min = list(ctrl.theta)
    th_max = list(ctrl.theta)
    win = 10 * fs                                    # 10 s windows
    sq = 0.0
    rms: list[float] = []
    umax = 0.0
    for k in range(100 * fs):
        j = k % n_per
        r = (yd[j], ydd[j])
        e = y - yd[j]
        sq += e * e
        u = ctrl.step(y, r, dt)
        y = plant.step(u, dt)
        if k % 97 == 0:                              # sample the estimates often (every ~10 ms)
            for i, t in enumerate(ctrl.theta):
                if t < th_min[i]:
                    th_min[i] = t
                if t > th_max[i]:
                    th_max[i] = t
            umax = max(umax, abs(u))
        if (k + 1) % win == 0:
            rms.append(math.sqrt(sq / win))
            sq = 0.0
    assert all(a <= m for a, m in zip(lo, th_min)) and all(m <= b for m, b in zip(th_max, hi))
    assert math.isfinite(y) and umax < 5.0
    # after the first window, the RMS error stays at the level it settled to (noise ~2 nm)
    settled = rms[1:]
    assert max(settled) < 1.2 * min(settled) + 1e-4, rms
    assert settled[-1] < 0.006, rms                  # µm: of the order of the sensor noise
