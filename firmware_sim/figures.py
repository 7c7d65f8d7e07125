"""Render, from the twin, the experiments of the thesis's figures 2.5, 3.2, 3.3, 3.4 and 3.6.

    python -m firmware_sim.figures --out DIR [--twin p753_e501] [--seed 1]

Writes fig2_5_initialisation_major_loop.png, fig3_2_ramp_vs_step.png,
fig3_3_rate_dependent_triangles.png, fig3_4_frequency_response.png and
fig3_6_step_first_5ms.png, each the same input as the thesis's figure, measured through the
twin's ADC (the way the bench measured it).
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import curve_fit  # noqa: E402
from scipy.signal import filtfilt, iirnotch  # noqa: E402

from firmware_sim import experiments as ex  # noqa: E402
from firmware_sim.params import TwinParams, load_twin_params  # noqa: E402
from firmware_sim.twin import Twin  # noqa: E402

FS_SLOW = 2_000.0
FS_FAST = 50_000.0


def fig2_5(p: TwinParams, seed: int, out: Path) -> Path:
    tw = Twin(p, FS_SLOW, seed=seed)
    ini = ex.initialise(tw)
    up, down = ex.major_loop(tw)
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    t = np.concatenate([ini.t_s, up.t_s, down.t_s])
    u = np.concatenate([ini.u_v, up.u_v, down.u_v])
    y = np.concatenate([ini.y_um, up.y_um, down.y_um])
    ax[0].plot(t, u)
    ax[0].set(xlabel="time (s)", ylabel="input u (V)", title="(a) input")
    ax[1].plot(t, y, lw=0.8)
    ax[1].set(xlabel="time (s)", ylabel="measured y (µm)", title="(b) output (ADC saturates at 12 µm)")
    ax[2].plot(ini.u_v, ini.y_um, lw=0.8, label="initialisation 0 → 10 → -2 V")
    ax[2].plot(np.concatenate([up.u_v, down.u_v]), np.concatenate([up.y_um, down.y_um]), lw=0.8,
               label="major loop -2 → 7 → -2 V")
    ax[2].set(xlabel="input u (V)", ylabel="measured y (µm)", title="(c) loops at 0.1 V/s")
    ax[2].legend(loc="upper left")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle("Twin, thesis Fig. 2.5: the initialisation loop and the major loop")
    fig.tight_layout()
    path = out / "fig2_5_initialisation_major_loop.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _initialised(p: TwinParams, seed: int) -> Twin:
    tw = Twin(p, FS_SLOW, seed=seed)
    ex.initialise(tw)
    return tw


def fig3_2(p: TwinParams, seed: int, out: Path) -> Path:
    fs = FS_SLOW
    tw = _initialised(p, seed)
    ex.run(tw, np.concatenate([ex.ramp_path([0.0], ex.RATE, fs, -2.0), ex.hold(0.0, 10.0, fs)]))
    s, r = copy.deepcopy(tw), copy.deepcopy(tw)
    step = ex.run(s, ex.hold(2.0, 25.0, fs))
    ramp = ex.run(r, np.concatenate([ex.ramp_path([2.0], ex.RATE, fs, 0.0), ex.hold(2.0, 5.0, fs)]))
    t0 = step.t_s[0]
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(step.t_s - t0, step.y_um, lw=0.8, label="2 V step")
    ax.plot(ramp.t_s - t0, ramp.y_um, lw=0.8, label="0.1 V/s ramp to 2 V")
    ax.set(xlabel="time (s)", ylabel="measured y (µm)",
           title="Twin, thesis Fig. 3.2: ramp and step from the same state")
    ax.legend()
    ax.grid(alpha=0.3)
    path = out / "fig3_2_ramp_vs_step.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig3_3(p: TwinParams, seed: int, out: Path) -> Path:
    base = _initialised(p, seed)
    fig, ax = plt.subplots(figsize=(8, 6))
    for rate, periods in ((0.1, 1), (1.0, 3), (10.0, 10)):
        rec = ex.triangle(copy.deepcopy(base), -2.0, 2.0, rate, periods)
        ax.plot(rec.u_v, rec.y_um, lw=0.7, label=f"{rate:g} V/s, {periods} period(s)")
    ax.set(xlabel="input u (V)", ylabel="measured y (µm)",
           title="Twin, thesis Fig. 3.3: 4 Vpp triangles at three rates")
    ax.legend()
    ax.grid(alpha=0.3)
    path = out / "fig3_3_rate_dependent_triangles.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig3_4(p: TwinParams, seed: int, out: Path) -> Path:
    fs = FS_FAST
    fig, (ag, ap) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for off in (-1.0, 0.0, 2.0, 3.0):
        tw = Twin(p, fs, seed=seed)
        ex.run(tw, np.concatenate([ex.ramp_path([off], 10.0, fs, 0.0), ex.hold(off, 0.5, fs)]))
        T, amp = 4.0, 0.03
        n = int(T * fs)
        t = np.arange(n) / fs
        u = off + amp * np.sin(2 * np.pi * (12_800.0 / (2 * T)) * t ** 2)
        rec = ex.run(tw, u)
        y = rec.y_um - np.polyval(np.polyfit(t, rec.y_um, 2), t)
        f = np.fft.rfftfreq(n, 1 / fs)
        h = np.fft.rfft(y) / np.fft.rfft(u - off)
        edges = np.arange(20.0, 9_000.0, 20.0)  # above ~9 kHz the response is under the noise
        hb = np.array([h[(f >= e) & (f < e + 20.0)].mean() for e in edges])
        fc = edges + 10.0
        ag.semilogx(fc, 20 * np.log10(np.abs(hb)), lw=0.8, label=f"offset {off:g} V")
        ap.semilogx(fc, np.degrees(np.unwrap(np.angle(hb))), lw=0.8)
    ag.set(ylabel="gain (dB re 1 µm/V)", title="Twin, thesis Fig. 3.4: small-signal sweeps (≈40 nm)")
    ap.set(xlabel="frequency (Hz)", ylabel="phase (deg)")
    ag.legend()
    for a in (ag, ap):
        a.grid(alpha=0.3, which="both")
    path = out / "fig3_4_frequency_response.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _step_model(t, k, b, t1, t2, td):
    tt = np.clip(t - td, 0.0, None)
    return k * (b * (1 - np.exp(-tt / t1)) + (1 - b) * (1 - np.exp(-tt / t2)))


def fig3_6(p: TwinParams, seed: int, out: Path) -> Path:
    fs = FS_FAST
    tw = Twin(p, fs, seed=seed)
    pre = ex.run(tw, ex.hold(0.0, 0.05, fs))
    rec = ex.run(tw, ex.hold(2.0, 0.01, fs))
    y0 = pre.y_um[-1000:].mean()
    raw = np.concatenate([pre.y_um, rec.y_um]) - y0
    y = raw.copy()
    for f0 in (5100.0, 5800.0):
        b, a = iirnotch(f0, 5.0, fs)
        y = filtfilt(b, a, y)
    n5 = int(0.005 * fs)
    t = rec.t_s[:n5] - pre.t_s[-1]
    yy = y[pre.y_um.size: pre.y_um.size + n5]
    prm, _ = curve_fit(_step_model, t, yy, p0=[3.0, 0.8, 2e-4, 2e-3, 1e-4],
                       bounds=([0, 0, 1e-5, 5e-4, 0], [20, 1, 2e-3, 2e-2, 5e-4]))
    k, frac, t1, t2, td = prm
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(t * 1e3, raw[pre.y_um.size: pre.y_um.size + n5], lw=0.6, alpha=0.6, label="measured")
    ax.plot(t * 1e3, yy, lw=0.9, label="notched at 5.1 and 5.8 kHz")
    ax.plot(t * 1e3, _step_model(t, *prm), "k--", lw=1,
            label=f"fit K({frac:.2f}/({t1 * 1e3:.3f}e-3 s+1) + {1 - frac:.2f}/({t2 * 1e3:.2f}e-3 s+1)),"
                  f" delay {td * 1e6:.0f} µs")
    ax.set(xlabel="time (ms)", ylabel="Δy (µm)", title="Twin, thesis Fig. 3.6: 2 V step, first 5 ms")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    path = out / "fig3_6_step_first_5ms.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


FIGURES = {"2.5": fig2_5, "3.2": fig3_2, "3.3": fig3_3, "3.4": fig3_4, "3.6": fig3_6}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Render the thesis's figures from the twin as PNG files.")
    ap.add_argument("--out", required=True, type=Path, help="output directory")
    ap.add_argument("--twin", default="p753_e501", help="bundled twin name or parameter file path")
    ap.add_argument("--seed", default=1, type=int)
    ap.add_argument("--only", choices=sorted(FIGURES), action="append", help="render only these figures")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    params = load_twin_params(args.twin)
    for key in args.only or sorted(FIGURES):
        print(FIGURES[key](params, args.seed, args.out))


if __name__ == "__main__":
    main()
