#!/usr/bin/env python3
"""Tuning the ARC with time harmonics (§4.3) for the twin: the 2.4 µm, 100 Hz sine at 10 kHz.

What sets e_F. The measured error is e = y_meas - y_d = (periodic tracking residual) + S·n + ...,
with n the sensor noise (white, σ ≈ 1.2 nm a sample on the twin) and S = 1/(1 + L) the loop's
sensitivity: the loop feeds the noise back, the stage follows -T·n, and the sensor adds n again.
For white noise the aperiodic part has RMS σ·sqrt(mean |S|²) over 0..Nyquist, and Bode's
sensitivity integral (∫ ln|S| dω ≥ 0) makes that mean ≥ 1: the floor is reached from above,
closer the flatter |S| is — a well-damped loop whose disturbance rejection at 100·n Hz comes from
the harmonic resonators (S = 0 at each, narrow) rather than from a high, lightly damped crossover.

For each setting this prints, on the measured position, e_M / L2 / e_F (nm) for a few seeds, and
for the first seed the split of e over the last 10 periods into its periodic part (the mean over
the periods, max |·|) and the rest (RMS, and that RMS over the sensor noise σ measured with the
stage held), next to sqrt(mean |S|²) of the linearised loop (scripts/arc_loop_margin.py's model at
the identified slope k_u and θ̂(0)) and its peak |S|.

    PYTHONPATH=. python scripts/harmonic_tuning_study.py [--init thesis|quick] [--seeds 1,2,3] [--only NAME]
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from arc_loop_margin import twin_dynamics  # noqa: E402

from piezo_hil.bench import BENCH_BRIDGE, BenchContext, BenchOptions, Row, RowContext, identify_model  # noqa: E402
from piezo_hil.control.arc import ARC, ARCConfig  # noqa: E402
from piezo_hil.control.harmonic import arc_time_harmonics  # noqa: E402
from piezo_hil.control.loop import arc_hold_loop  # noqa: E402
from piezo_hil.procedures.track import track  # noqa: E402
from piezo_hil.trajectories import Sine  # noqa: E402

FS = 10_000
F0 = 100.0
SINE = Sine(2.4, F0)


@dataclass(frozen=True)
class Setting:
    name: str
    hs: tuple[int, ...] = (1, 3, 5)
    k: float = 8000.0
    g13: tuple[float, float, float] = (8.0, 8e5, 8e5)
    g4: float = 2e6
    gh: float | tuple[float, ...] = 2e6     # harmonic adaptation rate, one for all or one per harmonic
    eps: float = 1e10
    d_max: float = 500.0
    amp: float = 500.0             # bounds of the harmonic amplitudes (±)
    identified: bool = False       # θ̂1..θ̂3(0) from the step fit and k_u
    scale: bool = False            # k and Γ × θ̂1(0)/1.6 (eq. 3.23's error dynamics at the identified θ1)
    rest: bool = False             # θ̂4(0) at rest
    lead: float = 0.0              # adapt the harmonics on the basis turned by lead·ψ_n (harmonic_adapt_phases)

    def config(self, c: RowContext) -> ARCConfig:
        m = len(self.hs)
        base = ARCConfig.thesis_ch4(self.hs)
        cfg = base.with_(k=self.k, eps=self.eps, d_max=self.d_max,
                         gamma=tuple(self.g13) + (self.g4,) + self.gh_pairs(),
                         theta_min=base.theta_min[:4] + (-self.amp,) * (2 * m),
                         theta_max=base.theta_max[:4] + (self.amp,) * (2 * m), theta4_at_rest=self.rest)
        if self.identified:
            cfg = c.identified(cfg)
        if self.scale:
            r = cfg.theta0[0] / 1.6
            cfg = cfg.with_(k=cfg.k * r, gamma=tuple(g * r for g in cfg.gamma))
        return cfg

    def gh_pairs(self) -> tuple[float, ...]:
        g = self.gh if isinstance(self.gh, tuple) else (self.gh,) * len(self.hs)
        return tuple(x for v in g for x in (v, v))

    def make(self, c: RowContext) -> ARC:
        from piezo_hil.control.harmonic import harmonic_adapt_phases
        cfg = self.config(c)
        psi = None
        if self.lead:
            psi = tuple(self.lead * p for p in harmonic_adapt_phases(F0, self.hs, cfg, c.step_fit, c.ku, FS))
        return arc_time_harmonics(F0, self.hs, cfg, psi)


def noise_gain(cfg: ARCConfig, hs: tuple[int, ...], slope: float,
               psi: tuple[float, ...] | None = None) -> tuple[float, float, float]:
    """sqrt(mean |S|²) over 1..4999 Hz, peak |S| and its frequency, of the linearised loop
    (``piezo_hil.control.loop.arc_hold_loop`` around scripts/arc_loop_margin.py's twin model
    scaled by the slope): each pair adapted on the basis turned by ψ is a resonator from e to v."""
    f = np.linspace(1.0, 0.5 * FS - 1.0, 20_000)
    L = arc_hold_loop(f, cfg, slope * twin_dynamics(FS, f), FS, hs, F0, psi)
    S = np.abs(1.0 / (1.0 + L))
    i = int(np.argmax(S))
    return float(np.sqrt(np.mean(S ** 2))), float(S[i]), float(f[i])


def split(res, periods: int = 10) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """(max |periodic part|, RMS of the rest) of e over the last ``periods`` periods, nm."""
    n = int(round(FS / F0))
    e = (res.y_um - res.yd_um)[-periods * n:].reshape(periods, n)
    per = e.mean(axis=0)
    rest = e - per
    return float(np.max(np.abs(per)) * 1e3), float(np.sqrt(np.mean(rest ** 2)) * 1e3)


def sensor_sigma_nm(held) -> float:  # type: ignore[no-untyped-def]
    from piezo_hil.hal import BridgeConfig
    b = copy.deepcopy(held)
    b.configure(BridgeConfig(sample_rate_hz=FS, safe_v=0.0, **BENCH_BRIDGE))
    b.arm()
    y = b.stream(np.zeros(FS)).y_um
    b.disarm()
    b.close()
    w = y.reshape(-1, 200)
    return float(np.sqrt(np.mean((w - w.mean(axis=1, keepdims=True)) ** 2)) * 1e3)


TUNED = dict(hs=(1, 2, 3, 4, 5), k=6000.0, g13=(4.0, 4e5, 4e5), g4=2e6, gh=3e5)   # the bench's twin-tuned row

SETTINGS = [
    Setting("thesis §4.5.1 (1,3,5, k 8000, Γ 2e6)", amp=50.0),
    Setting("thesis, θ̂(0) identified, k, Γ × θ̂1(0)/1.6", amp=50.0, identified=True, scale=True),
    Setting("thesis, θ̂(0) identified, k, Γ × θ̂1(0)/1.6, θ̂4 rest", amp=50.0, identified=True, scale=True, rest=True),
    Setting("  same, ψ_n", amp=50.0, identified=True, scale=True, rest=True, lead=1.0),
    Setting("  same, ψ_n, 1..9", hs=tuple(range(1, 10)), amp=50.0, identified=True, scale=True, rest=True, lead=1.0),
    Setting("twin-tuned 1..5 k 6000 (the old bench row)", **TUNED),
    Setting("twin-tuned 1..5, θ̂(0) identified", identified=True, **TUNED),
    Setting("twin-tuned 1..5, θ̂(0) identified, θ̂4(0) at rest", identified=True, rest=True, **TUNED),
    Setting("1..9 k 3500 Γ 4,4e5 γ4 2e6 Γh 3e5 ψ", hs=tuple(range(1, 10)), k=3500.0,
            g13=(4.0, 4e5, 4e5), g4=2e6, gh=3e5, identified=True, rest=True, lead=1.0),
    Setting("bench's twin-tuned: same with Γh 2e5", hs=tuple(range(1, 10)), k=3500.0,
            g13=(4.0, 4e5, 4e5), g4=2e6, gh=2e5, identified=True, rest=True, lead=1.0),
    Setting("  same without ψ (eq. 3.15 as printed)", hs=tuple(range(1, 10)), k=3500.0,
            g13=(4.0, 4e5, 4e5), g4=2e6, gh=3e5, identified=True, rest=True),
]


def sweep2() -> list[Setting]:
    """Rates per harmonic: fast where the resonator sits far below the crossover (100, 200 Hz), slow
    near it; k around the damped range."""
    out = []
    for hs in ((1, 2, 3, 4), (1, 2, 3, 4, 5), (1, 2, 3, 4, 5, 6)):
        for k in (3000.0, 3500.0, 4000.0, 5000.0):
            for name, sched in (("1e6..3e4", (1e6, 6e5, 3e5, 1e5, 5e4, 3e4)), ("3e5..3e4", (3e5, 3e5, 2e5, 1e5, 5e4, 3e4)),
                                ("1e6,1e6,3e5,1e5,3e4", (1e6, 1e6, 3e5, 1e5, 3e4, 1e4)),
                                ("2e6,1e6,3e5,1e5,1e4", (2e6, 1e6, 3e5, 1e5, 1e4, 1e4))):
                out.append(Setting(f"1..{len(hs)} k {k:.0f} Γh {name} id", hs=hs, k=k, g13=(4.0, 4e5, 4e5), g4=2e6,
                                   gh=sched[:len(hs)], identified=True, rest=True))
    return out


def sweep3() -> list[Setting]:
    """Harmonics adapted on the phase-turned basis (ψ_n from the identified dynamics)."""
    out = []
    for lead in (1.0, -1.0):
        for hs in ((1, 2, 3, 4, 5), tuple(range(1, 8)), tuple(range(1, 10)), tuple(range(1, 12))):
            for k in (2500.0, 3000.0, 4000.0):
                for gh in (1e5, 3e5):
                    out.append(Setting(f"1..{len(hs)} k {k:.0f} Γh {gh:.0e} id ψ×{lead:+.0f}", hs=hs, k=k,
                                       g13=(4.0, 4e5, 4e5), g4=2e6, gh=gh, identified=True, rest=True, lead=lead))
    return out


def _psi_grid(harmonic_sets: tuple[tuple[int, ...], ...], ks: tuple[float, ...],
              g13s: tuple[tuple[float, float, float], ...], g4s: tuple[float, ...],
              ghs: tuple[float, ...]) -> list[Setting]:
    """Every combination, each harmonic adapted on its basis turned by ψ_n, θ̂(0) identified, θ̂4(0) at rest."""
    return [Setting(f"1..{len(hs)} k {k:.0f} Γ {g13[0]:g},{g13[1]:.0e} γ4 {g4:.0e} Γh {gh:.0e} ψ",
                    hs=hs, k=k, g13=g13, g4=g4, gh=gh, identified=True, rest=True, lead=1.0)
            for hs in harmonic_sets for k in ks for g13 in g13s for g4 in g4s for gh in ghs]


def sweep4() -> list[Setting]:
    """Around the best of sweep3: θ̂1..θ̂3's and θ̂4's rates, k, the harmonics, with ψ_n."""
    return _psi_grid(((1, 2, 3, 4, 5), tuple(range(1, 8))), (3500.0, 4000.0, 5000.0),
                     ((2.0, 2e5, 2e5), (4.0, 4e5, 4e5), (8.0, 8e5, 8e5)), (5e5, 2e6), (1e5, 2e5))


def sweep5() -> list[Setting]:
    """Between the fast and the slow θ adaptation of sweep4, harmonics 1..7 and 1..9 with ψ_n."""
    return _psi_grid((tuple(range(1, 8)), tuple(range(1, 10))), (3500.0, 4000.0, 4500.0),
                     ((3.0, 3e5, 3e5), (4.0, 4e5, 4e5), (6.0, 6e5, 6e5)), (1e6, 2e6), (2e5, 3e5))


def sweep() -> list[Setting]:
    out = list(SETTINGS)
    for hs_name, hs in (("1..5", (1, 2, 3, 4, 5)), ("1..7", tuple(range(1, 8))), ("1,3,5", (1, 3, 5)),
                        ("1..9", tuple(range(1, 10)))):
        for k in (2000.0, 3000.0, 4000.0, 6000.0):
            for gh in (1e5, 3e5, 1e6):
                out.append(Setting(f"{hs_name} k {k:.0f} Γh {gh:.0e} id", hs=hs, k=k, g13=(4.0, 4e5, 4e5), g4=2e6,
                                   gh=gh, identified=True, rest=True))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--init", choices=("thesis", "quick"), default="thesis")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--only", default="", help="comma-separated substrings of setting names")
    ap.add_argument("--sweep", action="store_true", help="the whole sweep (harmonics × k × Γ_h) too")
    ap.add_argument("--sweep2", action="store_true", help="the per-harmonic rates sweep")
    ap.add_argument("--sweep3", action="store_true", help="harmonics adapted on the phase-turned basis")
    ap.add_argument("--sweep4", action="store_true", help="around the best of sweep3")
    ap.add_argument("--sweep5", action="store_true", help="between sweep4's fast and slow θ adaptation")
    ap.add_argument("--periods", type=float, default=20.0)
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    settings = (sweep() if a.sweep else sweep2() if a.sweep2 else sweep3() if a.sweep3 else sweep4() if a.sweep4
                else sweep5() if a.sweep5 else SETTINGS)
    if a.only:
        settings = [s for s in settings if any(w.strip() in s.name for w in a.only.split(","))]
    ctxs = {}
    for seed in seeds:
        opts = BenchOptions(init_rate_v_per_s=0.1 if a.init == "thesis" else 10.0,
                            hold_s=10.0 if a.init == "thesis" else 0.5, seed=seed)
        ctx = BenchContext(opts, identify_model(opts))
        ctxs[seed] = ctx.row(Row("sine", "study", lambda c: None, SINE, FS))
    c1 = ctxs[seeds[0]]
    sigma = sensor_sigma_nm(c1.bench.held(FS, 0.0))
    print(f"init {a.init}; seeds {seeds}; {a.periods:g} periods; k_u (2.4 µm loop from 0 V) {c1.ku:.3f} µm/V; "
          f"step fit b0 {c1.step_fit.fast_fraction:.3f} τ2 {c1.step_fit.tau2_s * 1e3:.2f} ms; sensor σ "
          f"{sigma:.2f} nm")
    print(f"{'setting':44s} | {'e_M / L2 / e_F, seed ' + str(seeds[0]):24s} | {'worst seed L2 / e_F':19s} | "
          f"{'mean L2 / e_F':13s} | {'periodic max':12s} | {'rest RMS (/σ)':14s} | {'√mean|S|², peak |S| @Hz':26s}")
    for s in settings:
        t0 = time.perf_counter()
        got = []
        detail = None
        for seed in seeds:
            c = ctxs[seed]
            b = copy.deepcopy(c.bench.held(FS, 0.0))
            try:
                res = track(b, s.make(c), SINE, rate_hz=FS, periods=a.periods, initialise=None, start=None,
                            held_v=0.0, bridge_opts=BENCH_BRIDGE)
                m = res.metrics["measured"]
                got.append((m.e_M_nm, m.L2_nm, m.e_F_nm))
                if detail is None:
                    detail = split(res)
            except Exception as exc:  # noqa: BLE001 - a setting that fails is reported
                got.append((float("nan"),) * 3)
                print(f"  {s.name}: seed {seed} failed: {type(exc).__name__}: {exc}")
            finally:
                b.close()
        cfg = s.config(c1)
        ctrl = s.make(c1)
        ng, peak, fpk = noise_gain(cfg, s.hs, c1.ku, getattr(ctrl.basis, "adapt_phase_rad", None))
        first = got[0]
        worst_l2 = max(g[1] for g in got)
        worst_ef = max(g[2] for g in got)
        per, rest = detail if detail else (float("nan"), float("nan"))
        mean_l2 = float(np.mean([g[1] for g in got]))
        mean_ef = float(np.mean([g[2] for g in got]))
        print(f"{s.name:44s} | {first[0]:6.1f} / {first[1]:5.2f} / {first[2]:5.2f}    | {worst_l2:6.2f} / {worst_ef:5.2f}"
              f"      | {mean_l2:5.2f} / {mean_ef:5.2f} | {per:8.2f}     | {rest:5.2f} ({rest / sigma:4.2f})   | {ng:5.2f}, {peak:4.2f} @ {fpk:5.0f}"
              f"   ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
