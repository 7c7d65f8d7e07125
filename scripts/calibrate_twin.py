"""How the hysteresis values of firmware_sim/twins/p753_e501.toml were obtained (prints them).

Step 1 (static shape and memory). The thesis identified an extended Dahl model on its stage's
outer loop (§2.4; bench facts: k = 1.961, σ = 0.356, h1 = 1.292, h2 = 3.12e-3, h3 = 1.36e-4,
h4 = 9.04e-6), and that model, identified from the outer loop alone, also predicted the stage's
first-order reversal curves and its 8th-order decreasing-amplitude sequence to 0.12-0.13 µm
(§2.5). So its closed form is the best record we have of the real stage's *whole* static
behaviour: outer loop (asymmetry, warp) and reversal curves. It is rescaled to targets 1-2
(y -> s·y, i.e. k·s, σ/s, h_i/s^i, with h1 scaled so the 9 V loop spans 14 µm with a 14 % gap)
and evaluated, from its closed-form branches, along the major loop, the first-order reversal
curves from the ascending branch (to 1, 3, 5, 7 V and back to -2 V) and from the descending
branch (to 5, 3, 1 V and back to 7 V). The Preisach operator (two terms of density
c·exp(κ(α+β))·(1 + ρ r/λ)·exp(-r/λ), r = α-β) plus the cubic reversible polynomial is fitted to
all of them by least squares, together with 12 µm at 7.5 V on the initialisation ramp
(target 1), about 15.5 µm at 10 V (open-loop travel of a P-753.11C: 12 µm closed-loop, ~15 µm
open-loop) and the Dahl model's slope just after a reversal at -1, 0, 2, 3 V (the small-signal
gain at the offsets of target 6; in the Preisach operator it is the reversible slope). This
computes the Dahl branches from their closed form; no host-side model code is used. The slow
creep weights are set in the file before this runs (0.013 each; docs/twin.md says why).

Step 2 (through the dynamics). The creep terms lag a 0.1 V/s ramp a little, so an overall
scale, a hysteresis scale and the offset are re-fitted by running the whole twin (1 kHz)
through the initialisation and the major loop, so that the *measured* targets hold.

Run: python scripts/calibrate_twin.py   (about two minutes; prints TOML lines)
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from scipy.optimize import brentq, least_squares  # noqa: E402

from firmware_sim import experiments as ex  # noqa: E402
from firmware_sim.params import TwinParams, load_twin_params  # noqa: E402
from firmware_sim.physics.preisach import Preisach  # noqa: E402
from firmware_sim.twin import Twin  # noqa: E402

K, SIGMA, H = 1.961, 0.356, (1.292, 3.12e-3, 1.36e-4, 9.04e-6)
U_BOT, Y_BOT, U_SPAN = -2.0, -3.0, 9.0  # the major loop -2 .. 7 V starts at -3 µm (target 2)

Dahl = tuple[float, float, tuple[float, ...]]


def dahl_u(y: np.ndarray | float, z: np.ndarray | float, d: Dahl) -> np.ndarray | float:
    """u = y/k + h1 z + Σ h_i y^i in loop coordinates (origin at the loop's bottom)."""
    k, _, h = d
    return y / k + h[0] * z + sum(hi * y ** (i + 2) for i, hi in enumerate(h[1:]))


def y_top(d: Dahl) -> float:
    return brentq(lambda y: dahl_u(y, 1 - math.exp(-d[1] * y), d) - U_SPAN, 1.0, 60.0)


def branch(d: Dahl, y0: float, z0: float, sign: float, y1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed-form branch opened at (y0, z0) in direction sign, to y1: (y, u, z)."""
    y = np.linspace(y0, y1, 1500)
    z = z0 + sign * (1 - np.exp(-d[1] * sign * (y - y0)))
    return y, dahl_u(y, z, d), z


def target_dahl() -> Dahl:
    """The thesis's model with y scaled by s and h1 by m: a 14 µm loop, 14 % gap over 9 V."""
    def make(x) -> Dahl:
        s, m = x
        return K * s, SIGMA / s, (H[0] * m,) + tuple(hi / s ** (i + 2) for i, hi in enumerate(H[1:]))

    def res(x):
        d = make(x)
        yt = y_top(d)
        y, ua, _ = branch(d, 0.0, 0.0, 1.0, yt)
        _, ud, _ = branch(d, yt, 1 - math.exp(-d[1] * yt), -1.0, 0.0)
        g = np.linspace(0.0, U_SPAN, 9001)
        gap = np.interp(g, ud[::-1], y[::-1]) - np.interp(g, ua, y)
        return [yt - 14.0, gap.max() / yt - 0.14]

    return make(least_squares(res, [1.09, 1.09], bounds=([0.8, 0.8], [1.4, 1.4]), diff_step=1e-4).x)


SWEEP_OFFSETS_V = np.array([-1.0, 0.0, 2.0, 3.0])  # the offsets of Fig. 3.4 (target 6)
SLOPE_WEIGHT = 20.0  # µm per µm/V: the reversible slope against the ~1800 curve residuals (µm)


def reversal_slope(d: Dahl, u_v: np.ndarray) -> np.ndarray:
    """dy/du just after a reversal on the ascending branch at u (µm/V): 1/(1/k + h1 σ + p'(y_r)).

    It is the small-signal gain at that offset (target 6: the same at -1, 0, 2, 3 V), and in the
    Preisach operator it is the reversible slope (the Everett function starts as d²)."""
    k, sig, h = d
    out = []
    for u in u_v:
        y = brentq(lambda y: dahl_u(y, 1 - math.exp(-sig * y), d) - (u - U_BOT), 0.0, 60.0)
        out.append(1.0 / (1.0 / k + h[0] * sig + sum((i + 2) * hi * y ** (i + 1) for i, hi in enumerate(h[1:]))))
    return np.array(out)


@dataclasses.dataclass(frozen=True)
class Segment:
    kind: str        # "asc-forc": from the bottom up to u_rev and back; "desc-forc": from 7 V down and back
    u_rev: float     # V, absolute
    u: np.ndarray    # the branch(es) in absolute V and µm, sorted by the order played
    y: np.ndarray


def dahl_segments(d: Dahl) -> list[Segment]:
    yt = y_top(d)
    zt = 1 - math.exp(-d[1] * yt)
    out = []
    for ur in (1.0, 3.0, 5.0, 7.0):  # first-order reversals from the ascending branch
        yr = brentq(lambda y: dahl_u(y, 1 - math.exp(-d[1] * y), d) - (ur - U_BOT), 0.0, 60.0)
        y1, u1, z1 = branch(d, 0.0, 0.0, 1.0, yr)
        y2, u2, _ = branch(d, yr, float(z1[-1]), -1.0, 0.0)
        out.append(Segment("asc-forc", ur, np.concatenate([u1, u2]) + U_BOT, np.concatenate([y1, y2]) + Y_BOT))
    for um in (5.0, 3.0, 1.0):  # first-order reversals from the descending branch
        ym = brentq(lambda y: dahl_u(y, zt - 1 + math.exp(-d[1] * (yt - y)), d) - (um - U_BOT), -1.0, yt)
        zm = zt - 1 + math.exp(-d[1] * (yt - ym))
        y1, u1, _ = branch(d, yt, zt, -1.0, ym)
        y2, u2, _ = branch(d, ym, zm, 1.0, yt)
        out.append(Segment("desc-forc", um, np.concatenate([u1, u2]) + U_BOT, np.concatenate([y1, y2]) + Y_BOT))
    return out


def _branch_interp(u_seg: np.ndarray, y_seg: np.ndarray, uq: np.ndarray) -> np.ndarray:
    """y at inputs uq on one monotone branch (u increasing or decreasing)."""
    return np.interp(uq, u_seg, y_seg) if u_seg[-1] > u_seg[0] else np.interp(uq, u_seg[::-1], y_seg[::-1])


N_TERM = 2  # a ridge term and a narrow one (λ at its 1 V bound: nearly reversible, falling slope)
N_LAT = 3  # the reversible polynomial's order (a 4th coefficient does not help)
BOUNDS = ([0.0, -0.1, 1.0, 0.0] * N_TERM + [0.0, -0.01, -1e-4, -1e-6][:N_LAT] + [-30.0],   # c, ρ >= 0: μ >= 0
          [1.0, 0.1, 500.0, 100.0] * N_TERM + [1.0, 0.01, 1e-4, 1e-6][:N_LAT] + [30.0])


def unpack(x: np.ndarray) -> tuple[list[float], list[float], list[float], list[float], list[float], float]:
    """x = (c, κ, λ, ρ) per term, the cubic's a_1..a_3, the offset."""
    n = N_TERM
    return (list(x[0:4 * n:4]), list(x[1:4 * n:4]), list(x[2:4 * n:4]), list(x[3:4 * n:4]),
            list(x[4 * n:4 * n + N_LAT]), float(x[4 * n + N_LAT]))


def preisach_curves(x: np.ndarray, segs: list[Segment], du: float = 0.02):
    """Static twin (Preisach + cubic + offset, no dynamics) along the initialisation and the segments."""
    c, kap, lam, rho, a, off = unpack(x)
    op = Preisach(c, kap, lam, rho, -30.0, 130.0, 0.0)

    def go(u0: float, u1: float) -> tuple[np.ndarray, np.ndarray]:
        uu = np.linspace(u0, u1, max(2, int(abs(u1 - u0) / du) + 1))
        v = 10.0 * uu
        return uu, op.update_block(v) + sum(ai * v ** (i + 1) for i, ai in enumerate(a)) + off

    ui, yi = go(0.0, 10.0)
    go(10.0, U_BOT)
    curves = []
    for s in segs:
        if s.kind == "asc-forc":
            u1, y1 = go(U_BOT, s.u_rev)
            u2, y2 = go(s.u_rev, U_BOT)
        else:
            go(U_BOT, U_BOT + U_SPAN)
            u1, y1 = go(U_BOT + U_SPAN, s.u_rev)
            u2, y2 = go(s.u_rev, U_BOT + U_SPAN)
            go(U_BOT + U_SPAN, U_BOT)
        n1 = 1500  # the Dahl segment's first branch
        t1 = _branch_interp(s.u[:n1], s.y[:n1], u1)
        t2 = _branch_interp(s.u[n1:], s.y[n1:], u2)
        curves.append((np.concatenate([u1, u2]), np.concatenate([y1, y2]), np.concatenate([t1, t2])))
    return ui, yi, curves


def static_fit() -> np.ndarray:
    d = target_dahl()
    print(f"target Dahl loop (thesis model rescaled): k {d[0]:.4f} µm/V, σ {d[1]:.4f} /µm, "
          f"h {[float(f'{v:.4g}') for v in d[2]]}")
    segs = dahl_segments(d)
    slope_t = reversal_slope(d, SWEEP_OFFSETS_V)

    def res(x):
        ui, yi, curves = preisach_curves(x, segs)
        r = [(y - t)[::3] for _, y, t in curves]
        r.append(np.array([3 * (np.interp(7.5, ui, yi) - 12.0), 0.5 * (yi[-1] - 15.5)]))
        a = unpack(x)[4]
        v = 10.0 * SWEEP_OFFSETS_V
        slope = sum((i + 1) * ai * v**i for i, ai in enumerate(a))
        r.append(SLOPE_WEIGHT * (10.0 * slope - slope_t))
        return np.concatenate(r)

    x0 = [3e-4, -0.005, 17.0, 20.0] + [1e-4, 0.01, 30.0, 1.0] * (N_TERM - 1) + [0.1, 0.0, 0.0, 0.0][:N_LAT] + [-2.0]
    r = least_squares(res, x0, bounds=BOUNDS, x_scale="jac")
    _, _, curves = preisach_curves(r.x, segs)
    worst = max(float(np.abs(y - t).max()) for _, y, t in curves)
    n = len(SWEEP_OFFSETS_V) + 2
    print(f"step 1: distance to the Dahl loop and reversal curves: rms "
          f"{np.sqrt(np.mean(r.fun[:-n] ** 2)) * 1e3:.1f} nm, max {worst * 1e3:.1f} nm; reversible slope at "
          f"{SWEEP_OFFSETS_V.tolist()} V: {np.round(slope_t + r.fun[-4:] / SLOPE_WEIGHT, 3).tolist()} µm/V "
          f"(Dahl {np.round(slope_t, 3).tolist()})")
    return r.x


def with_hysteresis(p: TwinParams, x: np.ndarray) -> TwinParams:
    c, kap, lam, rho, a, off = unpack(x)
    h = dataclasses.replace(p.hysteresis, term_density_um_per_v2=tuple(c), term_skew_per_v=tuple(kap),
                            term_decay_v=tuple(lam), term_shoulder=tuple(rho), lattice_um_per_v=tuple(a),
                            offset_um=off)
    return dataclasses.replace(p, hysteresis=h)


def dynamic_fit(p: TwinParams) -> TwinParams:
    """An overall scale, a hysteresis scale and the offset, through the whole twin (1 kHz), so
    that the *measured* targets 1-2 hold (the creep terms lag a 0.1 V/s ramp a little)."""
    h0 = p.hysteresis

    def make(x) -> TwinParams:
        s_all, s_h, off = x
        h = dataclasses.replace(
            h0, term_density_um_per_v2=tuple(w * s_all * s_h for w in h0.term_density_um_per_v2),
            lattice_um_per_v=tuple(a * s_all for a in h0.lattice_um_per_v), offset_um=off)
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
    print(f"term_density_um_per_v2 = {fmt(h.term_density_um_per_v2)}")
    print(f"term_skew_per_v = {fmt(h.term_skew_per_v)}")
    print(f"term_decay_v = {fmt(h.term_decay_v)}")
    print(f"term_shoulder = {fmt(h.term_shoulder)}")
    print(f"lattice_um_per_v = {fmt(h.lattice_um_per_v)}")
    print(f"offset_um = {h.offset_um:.5g}")


if __name__ == "__main__":
    main()
