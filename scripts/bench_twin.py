"""Benchmark of the bench twin (prints figures; asserts nothing).

- open loop: the full-loop initialisation plus one major loop at 0.1 V/s (about 410 s of
  bench time) through ``Twin.run_block``, at 10 kHz and at 50 kHz: wall time and real-time
  factor (bench seconds per wall second);
- closed loop: the cost of one ``Twin.step`` call (one sample), and of ``step`` plus a
  trivial pure-Python PI controller, i.e. what a 50 kHz closed loop in virtual time pays.

Run from the repository root:  python scripts/bench_twin.py [--quick]
Timings on a shared machine are noisy: the script reports CPU time (process_time, which
does not count time the process waits for a core) next to wall time, and the best of
a few repeats for the closed-loop figures.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from firmware_sim import experiments as ex  # noqa: E402
from firmware_sim.twin import Twin, load_twin_params  # noqa: E402


def open_loop(fs: float, seconds_cap: float | None) -> tuple[float, float, float]:
    params = load_twin_params("p753_e501")
    tw = Twin(params, fs, seed=1)
    u = np.concatenate([
        ex.ramp_path([10.0, -2.0], ex.RATE, fs, 0.0), ex.hold(-2.0, 10.0, fs),
        ex.ramp_path([7.0, -2.0], ex.RATE, fs, -2.0),
    ])
    if seconds_cap is not None:
        u = u[: int(seconds_cap * fs)]
    cal = tw.calibration
    codes = np.clip(np.rint((u - cal.dac_v_min) / cal.dac_lsb_v), 0, cal.dac_code_max).astype(np.int64)
    t0, c0 = time.perf_counter(), time.process_time()
    block = 1 << 20
    for i in range(0, codes.size, block):
        tw.run_block(codes[i:i + block])
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return codes.size / fs, wall, cpu


def closed_loop(fs: float, n: int) -> tuple[float, float]:
    """Best-of-3 CPU time per sample (s): Twin.step alone, and Twin.step with a PI controller."""
    tw = Twin(load_twin_params("p753_e501"), fs, seed=1)
    cal = tw.calibration
    code = tw.dac_code(1.0)
    step = tw.step
    best = float("inf")
    for _ in range(3):
        t0 = time.process_time()
        for _ in range(n):
            step(code)
        best = min(best, (time.process_time() - t0) / n)
    # with a small PI controller in the loop (pure Python, as a controller would be)
    y_ref, kp, ki, integ = 2.0, 0.2, 2000.0, 0.0
    dt = 1.0 / fs
    lsb, v0, a0 = cal.dac_lsb_v, cal.dac_v_min, cal.adc_v_min
    best_pi = float("inf")
    for _ in range(3):
        adc = 0
        t0 = time.process_time()
        for _ in range(n):
            y = (a0 + (adc - cal.adc_code_min) * cal.adc_lsb_v) * cal.sensor_um_per_v
            e = y_ref - y
            integ += ki * e * dt
            u = kp * e + integ
            c = int(round((u - v0) / lsb))
            c = 0 if c < 0 else 65535 if c > 65535 else c
            adc, _sat = step(c)
        best_pi = min(best_pi, (time.process_time() - t0) / n)
    return best, best_pi


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="open loop over the first 60 s of bench time only")
    args = ap.parse_args()
    cap = 60.0 if args.quick else None
    print("bench twin benchmark (p753_e501); shared machine: CPU time is the steadier figure")
    for fs in (10_000.0, 50_000.0):
        bench_s, wall, cpu = open_loop(fs, cap)
        print(f"open loop  {fs / 1e3:4.0f} kHz: {bench_s:6.1f} s of bench time in {wall:6.2f} s wall"
              f" / {cpu:6.2f} s CPU -> real-time factor {bench_s / wall:5.1f}x wall, {bench_s / cpu:5.1f}x CPU"
              f" ({cpu / (bench_s * fs) * 1e6:.2f} µs CPU/sample)")
    for fs in (10_000.0, 50_000.0):
        per, per_pi = closed_loop(fs, 50_000)
        print(f"closed loop {fs / 1e3:3.0f} kHz: Twin.step {per * 1e6:5.2f} µs CPU/sample;"
              f" with a pure-Python PI controller {per_pi * 1e6:5.2f} µs/sample"
              f" -> {1.0 / (per_pi * fs):4.1f}x real time")


if __name__ == "__main__":
    main()
