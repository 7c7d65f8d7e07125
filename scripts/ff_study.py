#!/usr/bin/env python3
"""ARC + Dahl feedforward on the twin (§3.5.1's 10 µm, 100 Hz sine at 50 kHz): where the model is evaluated.

Prints (quick initialisation, seed 1, measured position, nm):
1. the input the ARC alone produces, regressed on [1, y_d, ẏ_d] and on [1, y_d, ẏ_d, u_h(y_d)]
   (u_h: the Dahl model's friction along y_d, from the initialised state) - does the model
   predict the hysteresis the loop has to supply?
2. e_M / L2 / e_F and the error's 2nd-5th harmonics with the feedforward driven at y_d, at
   y_d + T ẏ_d (pure leads), and at g_d = H⁻¹ y_d from the identified step (StageDynamicsInverse).

    PYTHONPATH=. python scripts/ff_study.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import track_twin as tt  # noqa: E402

from piezo_hil.control.arc import DisturbanceFeedforward, StageDynamicsInverse  # noqa: E402
from piezo_hil.hal import open_bridge  # noqa: E402
from piezo_hil.models.dahl import DahlModel  # noqa: E402
from piezo_hil.procedures.track import TrackResult, track  # noqa: E402
from piezo_hil.trajectories import Sine  # noqa: E402

INIT = tt.lead_kw(rate_v_per_s=10.0, hold_s=0.5, start_v=-2.0)
FS = 50_000
N2 = 2 * FS // 100          # the last two periods


def run(ctrl: object) -> TrackResult:
    b = open_bridge("twin://?seed=1")
    try:
        return track(b, ctrl, Sine(10.0, 100.0), rate_hz=FS, periods=20, **INIT,  # type: ignore[arg-type]
                     anchor_offset_um=1.5)
    finally:
        b.close()


def harmonics_nm(r: TrackResult) -> list[float]:
    e = (r.y_um - r.yd_um)[-N2:]
    E = np.fft.rfft(e) * 2 / N2
    return [round(float(abs(E[2 * k])) * 1e3, 1) for k in range(2, 6)]


def main() -> None:
    p = tt.identified_dahl_params()
    tt._dahl_cache["p"] = p
    fit = tt.identified_step_fit()
    tt._dahl_cache["step"] = fit
    print(f"Dahl model: k {p.k:.3f} µm/V, σ {p.sigma:.3f}, h {tuple(round(h, 5) for h in p.h)}, "
          f"origin ({p.u0:.3f} V, {p.y0:.4f} µm)")
    print(f"step fit: a {fit.fast_fraction:.3f}, τ1 {fit.tau1_s * 1e6:.0f} µs, τ2 {fit.tau2_s * 1e3:.2f} ms, "
          f"delay {fit.delay_s * 1e6:.0f} µs")
    r = run(tt.offset_at_rest(tt.arc_10um(), True))
    print(f"ARC alone: start ({r.u0_v:.3f} V, {r.y0_um:.4f} µm)")
    mdl = DahlModel(p)
    mdl.reset_initialised()
    ff = DisturbanceFeedforward.from_dahl(mdl)
    uh = np.array([ff.step(v) for v in np.r_[r.y0_um, r.yd_um]])[1:][-N2:]
    u, yd, t = r.u_v[-N2:], r.yd_um[-N2:], r.t_s[-N2:]
    a = np.c_[np.ones(N2), yd, np.gradient(yd, t)]
    res1 = u - a @ np.linalg.lstsq(a, u, rcond=None)[0]
    a2 = np.c_[a, uh]
    c2 = np.linalg.lstsq(a2, u, rcond=None)[0]
    res2 = u - a2 @ c2
    print(f"  its input, last two periods: residual after [1, y_d, ẏ_d] {res1.std() * 1e3:.0f} mV rms; "
          f"coefficient on u_h(y_d) {c2[3]:.2f}; residual after adding u_h {res2.std() * 1e3:.0f} mV rms")
    m = r.metrics["measured"]
    print(f"  e_M / L2 / e_F {m.e_M_nm:.1f} / {m.L2_nm:.2f} / {m.e_F_nm:.1f}; harmonics 2-5 {harmonics_nm(r)}")
    cases: list[tuple[str, StageDynamicsInverse | None]] = [("FF at y_d", None)]
    cases += [(f"FF at y_d + {T * 1e3:.1f} ms·ẏ_d", StageDynamicsInverse(delay_s=T)) for T in (3e-4, 4e-4, 5e-4, 6e-4)]
    cases.append(("FF at g_d (step-fit inverse)", StageDynamicsInverse.from_step_fit(fit)))
    for name, dyn in cases:
        c = tt.offset_at_rest(tt.arc_dahl_span(10.0, dynamics=False), True)
        c.dynamics = dyn
        r = run(c)
        m = r.metrics["measured"]
        print(f"{name:30s}: e_M / L2 / e_F {m.e_M_nm:6.1f} / {m.L2_nm:5.2f} / {m.e_F_nm:5.1f}; "
              f"harmonics 2-5 {harmonics_nm(r)}", flush=True)


if __name__ == "__main__":
    main()
