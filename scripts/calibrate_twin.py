"""How the hysteresis values of firmware_sim/twins/p753_e501.toml were obtained (prints them).

Step 1 (static shape). The thesis identified an extended Dahl model on its stage's outer loop
(§2.4; bench facts: k = 1.961, σ = 0.356, h1 = 1.292, h2 = 3.12e-3, h3 = 1.36e-4,
h4 = 9.04e-6). Its closed-form loop, u = y/k + h1·z + h2 y² + h3 y³ + h4 y⁴ with
z = 1 - exp(-σ y) going up and z = z_r - 1 + exp(-σ (y_r - y)) coming down, is the best
record we have of the real loop's *shape* (asymmetry, warp). It is evaluated over the 9 V
major loop, scaled to the 14 µm range of target 2 and its branch gap widened to 1.9 µm
(14 %). The Preisach operator (two tanh terms) plus the cubic anhysteretic polynomial is
fitted to it by least squares, together with targets 1-2 (12 µm at 7.5 V on the
initialisation ramp, -3 µm and 11 µm at the major-loop ends) and an open-loop travel of
about 15.5 µm at 10 V (P-753.11C datasheet: 12 µm closed-loop, ~15 µm open-loop).
This computes the Dahl loop from its closed form; no host-side model code is used.

Step 2 (through the dynamics). The creep terms lag a 0.1 V/s ramp a little, so an overall
scale, a hysteresis scale and the offset are re-fitted by running the whole twin (1 kHz)
through the initialisation and the major loop, so that the *measured* targets hold.

Run: python scripts/calibrate_twin.py   (about a minute; prints TOML lines)
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from scipy.optimize import brentq, least_squares  # noqa: E402

from firmware_sim import experiments as ex  # noqa: E402
from firmware_sim.params import TwinParams, load_twin_params  # noqa: E402
from firmware_sim.physics.preisach import Preisach  # noqa: E402
from firmware_sim.twin import Twin  # noqa: E402

K, SIGMA, H1, H2, H3, H4 = 1.961, 0.356, 1.292, 3.12e-3, 1.36e-4, 9.04e-6


def dahl_loop() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Target branches y_a(u), y_d(u) on u = -2 .. 7 V (µm), shaped like the thesis's loop."""
    def branches(y_top: float):
        y = np.linspace(0.0, y_top, 2001)
        za = 1 - np.exp(-SIGMA * y)
        zd = za[-1] - 1 + np.exp(-SIGMA * (y_top - y))
        p = y / K + H2 * y**2 + H3 * y**3 + H4 * y**4
        return y, p + H1 * za, p + H1 * zd

    y_top = brentq(lambda yt: branches(yt)[1][-1] - 9.0, 5.0, 20.0)
    y, ua, ud = branches(y_top)
    u = np.linspace(0.0, 9.0, 901)
    ya = np.interp(u, ua, y) * 14.0 / y_top - 3.0
    yd = np.interp(u, ud, y) * 14.0 / y_top - 3.0
    mid, half = (ya + yd) / 2, (yd - ya) / 2
    half *= 1.9 / (2 * half.max())
    return u - 2.0, mid - half, mid + half


def static_fit() -> np.ndarray:
    u_t, ya_t, yd_t = dahl_loop()
    sel = np.arange(0, u_t.size, 20)

    def sim(x):
        c1, m1, w1, c2, m2, w2, a1, a2, a3, off = x
        op = Preisach([c1, c2], [m1, m2], [w1, w2], -30.0, 130.0, 0.0)

        def y_of(u: float) -> float:
            v = 10.0 * u
            return op.update(v) + a1 * v + a2 * v * v + a3 * v**3 + off

        up = np.arange(0.0, 10.0001, 0.02)
        init_up = np.array([y_of(u) for u in up])
        for u in np.arange(10.0, -2.0001, -0.02):
            y_of(u)
        uu = u_t[sel]
        ya = np.array([y_of(u) for u in uu])
        yd = np.array([y_of(u) for u in uu[::-1]])[::-1]
        return init_up, up, ya, yd

    def res(x):
        init_up, up, ya, yd = sim(x)
        y75 = np.interp(7.5, up, init_up)
        return np.concatenate([ya - ya_t[sel], yd - yd_t[sel],
                               [0.5 * (init_up[-1] - 15.5), 3 * (y75 - 12), 3 * (ya[-1] - 11),
                                3 * (ya[0] + 3), 3 * ((yd - ya).max() - 1.9)]])

    x0 = [3, 40, 60, 1, 90, 20, 0.12, -0.0005, 0, 0]
    lb = [0, -30, 3, 0, -30, 3, 0, -0.01, -1e-4, -30]
    ub = [15, 130, 400, 15, 130, 400, 1, 0.01, 1e-4, 30]
    r = least_squares(res, x0, bounds=(lb, ub))
    print(f"step 1: rms distance to the target loop {np.sqrt(np.mean(r.fun[:-5] ** 2)) * 1e3:.1f} nm")
    return r.x


def with_hysteresis(p: TwinParams, x: np.ndarray) -> TwinParams:
    c1, m1, w1, c2, m2, w2, a1, a2, a3, off = x
    h = dataclasses.replace(p.hysteresis, term_weight_um=(c1, c2), term_center_v=(m1, m2),
                            term_width_v=(w1, w2), lattice_um_per_v=(a1, a2, a3), offset_um=off)
    return dataclasses.replace(p, hysteresis=h)


def dynamic_fit(p: TwinParams) -> TwinParams:
    h0 = p.hysteresis

    def make(x) -> TwinParams:
        s_all, s_h, off = x
        h = dataclasses.replace(h0, term_weight_um=tuple(w * s_all * s_h for w in h0.term_weight_um),
                                lattice_um_per_v=tuple(a * s_all for a in h0.lattice_um_per_v),
                                offset_um=off)
        return dataclasses.replace(p, hysteresis=h)

    def res(x):
        fs = 1000.0
        tw = Twin(make(x), fs, seed=3)
        ini = ex.initialise(tw)
        up, dn = ex.major_loop(tw)
        g = np.linspace(-1.9, 6.9, 89)
        ya = ex.bin_branch(up.u_v, up.y_um, g, 0.1)
        yd = ex.bin_branch(dn.u_v, dn.y_um, g, 0.1)
        lo, hi = up.y_um[:500].mean(), up.y_um[-500:].mean()
        sat = ini.u_v[np.argmax(ini.saturated)]
        return [lo + 3, hi - 11, (np.max(yd - ya) / (hi - lo) - 0.14) * 14, (sat - 7.5) * 0.5]

    r = least_squares(res, [1.0, 1.0, h0.offset_um], diff_step=1e-3)
    print("step 2: residuals (µm, µm, scaled %, scaled V):", np.round(r.fun, 4).tolist())
    return make(r.x)


def main() -> None:
    base = load_twin_params("p753_e501")
    p = dynamic_fit(with_hysteresis(base, static_fit()))
    h = p.hysteresis
    fmt = lambda xs: "[" + ", ".join(f"{v:.6g}" for v in xs) + "]"  # noqa: E731
    print(f"term_weight_um = {fmt(h.term_weight_um)}")
    print(f"term_center_v = {fmt(h.term_center_v)}")
    print(f"term_width_v = {fmt(h.term_width_v)}")
    print(f"lattice_um_per_v = {fmt(h.lattice_um_per_v)}")
    print(f"offset_um = {h.offset_um:.5g}")


if __name__ == "__main__":
    main()
