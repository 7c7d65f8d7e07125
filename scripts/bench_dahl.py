"""Cost and accuracy of the Dahl model's two forms, beside the thesis's forward-difference form.

    PYTHONPATH=. python scripts/bench_dahl.py

Prints, measured in this process (timings on a shared machine are noisy):
* per-sample cost of DahlModel.update (analytic branches, memory stack) and of a
  forward-difference Euler step of eq. 2.6 with the same memory (the thesis's C form, §2.7);
* throughput of DahlModel.evaluate along a whole trajectory;
* the error of each against the exact solution as the step in y grows — the
  analytic form's error does not depend on the step, Euler's does.
"""

from __future__ import annotations

import math
import time

import numpy as np

from piezo_hil.models.dahl import THESIS_PARAMS, DahlModel


class EulerDahl:
    """Forward-difference discretisation of (1/σ) dz/ds + z = z_i + sgn(v) with the same reversal memory."""

    def __init__(self, sigma: float, y: float) -> None:
        self.sigma = sigma
        self.ys = [math.inf, -math.inf, math.inf]
        self.zs = [1.0, 0.0, 1.0]
        self.d = -1.0
        self.y = y
        self.z = 0.0

    def update(self, y: float) -> float:
        d = self.d
        if (y - self.y) * d < 0.0:
            self.ys.append(self.y)
            self.zs.append(self.z)
            d = -d
            self.d = d
        while len(self.ys) > 3 and (y - self.ys[-2]) * d >= 0.0:
            del self.ys[-2:]
            del self.zs[-2:]
        ds = abs(y - self.y)
        self.z += self.sigma * ds * (self.zs[-1] + d - self.z)
        self.y = y
        return self.z


def trajectory(n: int, seed: int = 0, noise: float = 0.01) -> np.ndarray:
    """20 periods of a decaying sine in 0..14 µm, n samples, with sensor-like noise (µm rms)."""
    t = np.linspace(0.0, 1.0, n)
    rng = np.random.default_rng(seed)
    return 7.0 + 7.0 * np.sin(2 * np.pi * 20 * t) * (1 - 0.7 * t) + noise * rng.standard_normal(n)


def per_sample(fn, y: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    yl = y.tolist()
    t0 = time.perf_counter()
    for v in yl:
        fn(v)
    return (time.perf_counter() - t0) / len(yl)


def main() -> None:
    n = 200_000
    y = trajectory(n)
    p = THESIS_PARAMS
    m = DahlModel(p)
    m.reset_initialised(y[0])
    e = EulerDahl(p.sigma, y[0])
    base = [0.0]

    def bare(v: float) -> float:     # the Python call floor: one attribute store
        base[0] = v
        return v

    t_bare = per_sample(bare, y)
    t_upd = per_sample(m.update, y)
    t_eul = per_sample(e.update, y)
    m2 = DahlModel(p)
    m2.reset_initialised(y[0])
    t_step = per_sample(m2.step, y)
    def vec(yy: np.ndarray) -> float:
        m3 = DahlModel(p)
        m3.reset_initialised(yy[0])
        t0 = time.perf_counter()
        m3.evaluate(yy)
        return (time.perf_counter() - t0) / yy.size

    t_vec = vec(y)
    smooth = trajectory(n, noise=0.0)
    t_smooth = vec(smooth)
    print(f"samples: {n}; reversals kept at the end: {m.depth}")
    print(f"  bare python call          {t_bare * 1e9:8.0f} ns/sample")
    print(f"  DahlModel.update (z)      {t_upd * 1e9:8.0f} ns/sample")
    print(f"  DahlModel.step (u, eq.2.8){t_step * 1e9:8.0f} ns/sample")
    print(f"  Euler eq. 2.6 (thesis C)  {t_eul * 1e9:8.0f} ns/sample")
    print(f"  DahlModel.evaluate, noisy {t_vec * 1e9:8.0f} ns/sample  (a reversal at most samples)")
    print(f"  DahlModel.evaluate, smooth{t_smooth * 1e9:8.0f} ns/sample  ({1 / t_smooth / 1e6:.1f} M samples/s, "
          f"{int(np.count_nonzero(np.diff(np.sign(np.diff(smooth)))))} reversals)")
    print("accuracy against the exact state on a 0 → 14 → 0 µm loop, by step in y:")
    print("   step µm   analytic max|Δz|   Euler max|Δz|")
    for step in (0.001, 0.01, 0.1, 0.5, 1.0):
        k = int(round(14 / step))
        yy = np.concatenate([np.linspace(0, 14, k + 1), np.linspace(14, 0, k + 1)[1:]])
        exact = np.where(np.arange(yy.size) <= k, 1 - np.exp(-p.sigma * yy),
                         (1 - math.exp(-p.sigma * 14)) - 1 + np.exp(-p.sigma * (14 - yy)))
        a = DahlModel(p)
        a.reset_initialised(0.0)
        za = a.evaluate(yy)
        eu = EulerDahl(p.sigma, 0.0)
        ze = np.array([eu.update(v) for v in yy])
        print(f"  {step:7.3f}   {np.max(np.abs(za - exact)):16.2e}   {np.max(np.abs(ze - exact)):13.2e}")


if __name__ == "__main__":
    main()
