#!/usr/bin/env python3
"""Why the thesis's chapter-4 gains oscillate on the twin at 10 kHz: the ARC's linearised loop.

Around a point of the trajectory the ARC (eq. 3.20, forward difference) is the linear filter

    u[k+1] = u[k] + dt·(θ̂2 y[k] - θ̂3 u[k] - (k + h²/4ε)(y[k] - y_d[k]) + ...)

so the loop gain from y back to y is L(z) = dt (k_tot - θ̂2)/(z - 1 + θ̂3 dt) · S · G(z), with
S = dy/du the stage's local (incremental) slope in µm/V and G(z) the twin's dynamics from the
DAC to the ADC normalised to unit static gain: amplifier (first order), relaxation (the 0.152 /
2.36 ms terms and creep), the two modes, the sensor filter and its delay, each exactly as the
twin discretises it. This prints, for each rate and gain set, the crossover, the phase margin
at a few slopes, and the critical slope S_crit above which the loop is unstable; then the
slopes the twin actually shows along a 2.4 µm loop (quasi-static, from the initialised state).

    PYTHONPATH=. python scripts/arc_loop_margin.py
"""

from __future__ import annotations

import numpy as np

from firmware_sim.twin import Twin, load_twin_params
from piezo_hil.hal import BridgeConfig, open_bridge
from piezo_hil.procedures.initialise import InitConfig
from piezo_hil.procedures.track import StartConfig, full_loop_initialise


def twin_dynamics(fs: int, f_hz: np.ndarray) -> np.ndarray:
    """G(e^{jωT}) from the held DAC input to the ADC reading at the end of the sample, unit DC."""
    tw = Twin(load_twin_params("p753_e501"), sample_rate_hz=fs, seed=1)
    zi = np.exp(-2j * np.pi * f_hz / fs)                 # z^-1
    a = tw.amplifier.decay
    amp = (1 - a) / (1 - a * zi)                         # V[k] = a V[k-1] + (1-a) G u[k]
    lti = np.zeros_like(zi)
    for lam, g, c, real in zip(tw._lam, tw._g_r, tw._c_sense, tw.modal.is_real):
        hm = c * g / (1 - lam * zi)                      # x[k] = λ x[k-1] + γ r[k], out c x[k]
        if real:
            lti += hm.real if np.isrealobj(hm) else hm
        else:                                            # one of the pair kept, weight doubled
            hc = np.conj(c) * np.conj(g) / (1 - np.conj(lam) * zi)
            lti += (hm + hc) / 2
    dc = 0.0
    for lam, g, c, real in zip(tw._lam, tw._g_r, tw._c_sense, tw.modal.is_real):
        v = c * g / (1 - lam)
        dc += v.real
    n, phi = tw._delay_n, tw._delay_phi
    delay = (1 - phi) * zi ** n + phi * zi ** (n + 1)
    return amp * (lti / dc) * delay


def loop(fs: int, k_tot: float, th2: float, th3: float, slope: float, f: np.ndarray,
         g_offset: float = 0.0, harmonics: tuple[tuple[float, float], ...] = ()) -> np.ndarray:
    """The parts of the adaptation that are time-invariant are included exactly: θ̂4 (regressor 1)
    is an integral feedback -γ4 ∫e, and each harmonic pair (cos nωt, sin nωt) adapted with gain γ is
    the resonator -γ Σ_m dt cos(nω m dt) e[k-m] (an internal model at nω; ≈ γ/s far above nω).
    ``harmonics`` = ((f_n Hz, γ), ...). θ̂1..θ̂3 are frozen (their regressors vary along the path)."""
    z = np.exp(2j * np.pi * f / fs)
    zi = 1 / z
    dt = 1.0 / fs
    c = (k_tot - th2) + g_offset * dt * zi / (1 - zi)
    for fn, g in harmonics:
        cw = np.cos(2 * np.pi * fn / fs)
        c = c + g * dt * (zi * cw - zi ** 2) / (1 - 2 * cw * zi + zi ** 2)
    return dt * c / (z - 1 + th3 * dt) * slope * twin_dynamics(fs, f)


def margins(L: np.ndarray, f: np.ndarray) -> tuple[float, float]:
    """(crossover Hz, phase margin deg) at the last (highest) gain crossover of a loop on f;
    the harmonic resonators make |L| infinite at nω, so earlier crossings are theirs."""
    mag = np.abs(L)
    above = np.nonzero(mag >= 1.0)[0]
    i = int(above[-1]) + 1 if above.size else 0
    pm = (float(np.degrees(np.angle(L[i]))) + 360.0) % 360.0 - 180.0
    return float(f[i]), pm


def critical_slope(fs: int, k: float, g4: float, hs: tuple[tuple[float, float], ...],
                   f: np.ndarray) -> float:
    """The slope S (µm/V) at which the phase margin reaches 0 (bisection on 0.2..6 µm/V)."""
    lo, hi = 0.2, 6.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if margins(loop(fs, k, 600.0, 600.0, mid, f, g4, hs), f)[1] > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def quasi_static_slopes(span_um: float = 2.4, seed: int = 1) -> dict[str, float]:
    """dy/du along a 2.4 µm loop from 0 V after a (quick) full-loop initialisation, at 1 kHz,
    0.1 V/s-class slow cycling: the hysteresis's own incremental slope without dynamics."""
    fs = 1000
    b = open_bridge(f"twin://?seed={seed}")
    full_loop_initialise(b, InitConfig(rate_v_per_s=10.0, hold_s=0.5), StartConfig(hold_s=0.5, rate_v_per_s=10.0), rate_hz=fs)
    b.configure(BridgeConfig(sample_rate_hz=fs, safe_v=0.0))
    b.arm()
    t = np.arange(0, 3.0, 1 / fs)
    amp_v = span_um / 1.0                                   # first guess, refined once
    out = {}
    for _ in range(2):
        u = amp_v / 2 * (1 - np.cos(2 * np.pi * 1.0 * t))   # 1 Hz, three cycles
        y = b.stream(u).y_um
        got = float(np.ptp(y[-fs:]))
        amp_v *= span_um / got
    u = amp_v / 2 * (1 - np.cos(2 * np.pi * 1.0 * t))
    y = b.stream(u).y_um
    b.disarm()
    b.close()
    uu, yy = u[-fs:], y[-fs:]
    # smooth over 20 ms before differencing (sensor noise)
    w = 20
    ker = np.ones(w) / w
    us, ys = np.convolve(uu, ker, "valid"), np.convolve(yy, ker, "valid")
    du, dy = np.diff(us), np.diff(ys)
    ok = np.abs(du) > 0.2 * np.max(np.abs(du))
    s = dy[ok] / du[ok]
    out["u_pp_v"] = float(np.ptp(uu))
    out["chord"] = float(np.ptp(yy) / np.ptp(uu))
    out["min"] = float(np.min(s))
    out["median"] = float(np.median(s))
    out["max"] = float(np.max(s))
    return out


def check_against_bridge(fs: int, f_hz: tuple[float, ...] = (20.0, 100.0, 300.0, 600.0, 900.0, 1200.0)) -> None:
    """The G(z) used above against the small-signal response measured through the bridge."""
    from piezo_hil.identification.dynamics import frequency_response

    b = open_bridge("twin://?seed=1")
    full_loop_initialise(b, InitConfig(rate_v_per_s=10.0, hold_s=0.5), StartConfig(hold_s=0.5, rate_v_per_s=10.0), rate_hz=fs)
    fr = frequency_response(b, offsets_v=(0.0,), freqs_hz=f_hz, rate_hz=fs)
    b.close()
    g = twin_dynamics(fs, np.array(f_hz))
    gm = fr.gain_um_per_v[0]
    print(f"check at {fs // 1000} kHz, 35 mV sines at 0 V through the bridge: f Hz / measured gain µm/V, "
          f"phase° / G(z)·gain(20 Hz) and its phase°")
    for i, f in enumerate(f_hz):
        print(f"  {f:6.0f} | {gm[i]:.3f} {fr.phase_deg[0][i]:7.1f} | "
              f"{abs(g[i]) / abs(g[0]) * gm[0]:.3f} {np.degrees(np.angle(g[i])):7.1f}")


def main() -> None:
    f = np.linspace(1.0, 4999.0, 20000)
    b0 = 0.7642 / (1 - 0.068)                               # fast fraction of the relaxation
    h135 = lambda g: tuple((100.0 * n, g) for n in (1, 3, 5))        # noqa: E731
    h1to5 = lambda g: tuple((100.0 * n, g) for n in range(1, 6))     # noqa: E731
    sets = [("ch.3, 50 kHz", 50_000, 7000.0, 1e6, ()),
            ("ch.4 1,3,5, 10 kHz", 10_000, 8000.0, 2e6, h135(2e6)),
            ("ch.4 1,3,5, 50 kHz", 50_000, 8000.0, 2e6, h135(2e6)),
            ("ch.4 no harm., 10 kHz", 10_000, 8000.0, 2e6, ()),
            ("tuned 1..5, 10 kHz", 10_000, 6000.0, 2e6, h1to5(3e5))]
    print("linearised ARC loop on the twin (θ̂2 = θ̂3 = 600; vs2 neglected: h²/4ε ≈ 15-150 ≪ k;\n θ̂4 and harmonic adaptation included exactly, θ̂1..θ̂3 frozen)")
    print(f"{'gains':22s} | {'S µm/V':6s} | {'θ1 = 1/(b0 S)':13s} | {'k/θ1 Hz':8s} | "
          f"{'crossover Hz':12s} | {'PM deg':6s}")
    t2 = t3 = 600.0
    for name, fs, k, g4, hs in sets:
        for S in (0.625, 1.0, 1.31, 1.6):
            fc, pm = margins(loop(fs, k, t2, t3, S, f, g4, hs), f)
            th1 = 1.0 / (b0 * S)
            print(f"{name:22s} | {S:6.3f} | {th1:13.2f} | {k / th1 / 2 / np.pi:8.0f} | {fc:12.0f} | "
                  f"{pm:6.1f}")
        gm1 = critical_slope(fs, k, g4, hs, f)
        print(f"{name:22s} | critical slope S_crit = {gm1:.3f} µm/V (θ1 = {1 / (b0 * gm1):.2f})")
    s = quasi_static_slopes()  # noqa
    print(f"twin, 2.4 µm loop from 0 V (quasi-static, 1 Hz): u p-p {s['u_pp_v']:.3f} V, chord slope "
          f"{s['chord']:.3f}, incremental slope min / median / max {s['min']:.3f} / {s['median']:.3f} / "
          f"{s['max']:.3f} µm/V")
    check_against_bridge(10_000)


if __name__ == "__main__":
    main()
