#!/usr/bin/env python3
"""Telemetry cost and throughput, measured side by side in one process.

1. Loop overhead: a realistic control tick (reference, plant, ARC-like controller with four
   parameter estimates, about 16 µs of Python, the tick of the twin step + ARC) run with
   recording off, with the NullRecorder, with a publisher without sinks (the hot path alone),
   with the MCAP sink, the Rerun sink (saving an .rrd) and both, in threads and in a host
   process. The loop calls ``rec.sample`` as ``procedures.track`` does (the controller's terms
   as a tuple, θ̂ as a sequence). Repetitions are interleaved in shuffled order so that machine
   load hits all alike; the load average is printed with each section.
2. Sustained rate: the loop (lightest tick) paced at 50 kHz wall clock for a few seconds, both
   sinks on, 15 fields per sample: samples produced, lost, and the late-tick fraction; and an
   end-to-end rate: samples recorded as fast as possible, timed until every sink wrote them.
3. Sink capacity: how many samples/s each sink's worker can write (blocks fed directly).

0. The real loop: ``procedures.track`` on twin:// (servo step + ARC + reference filter), timed
   from its first to its last hook call, with recording off and with each sink configuration.

Usage: PYTHONPATH=. python scripts/bench_telemetry.py [--ticks 40000] [--reps 12] [--paced-s 5]
       [--tick-us 16.5] [--sections real,overhead,sustained,capacity]
Timings depend on the machine and its load; they are printed, never asserted.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import random
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("CI", "1")  # no Rerun analytics

import numpy as np  # noqa: E402

from piezo_hil.hal.rt import machine_cpu_jiffies  # noqa: E402
from piezo_hil.telemetry.mcap_sink import McapSink  # noqa: E402
from piezo_hil.telemetry.publisher import NullRecorder, Publisher, RunInfo, SampleBlock  # noqa: E402
from piezo_hil.telemetry.rerun_sink import RerunSink  # noqa: E402
from piezo_hil.telemetry.schema import SampleLayout  # noqa: E402

FS = 50_000.0
DT = 1.0 / FS
TERMS = ("u_a", "u_s1", "u_s2", "s")
THETA = ("theta_1", "theta_2", "theta_3", "theta_4")


class Loop:
    """A first-order stage (τ = 152 µs, gain 1.2 µm/V) under an ARC-like law with 4 projected estimates."""

    TAU_S, GAIN = 152e-6, 1.2

    def __init__(self, inner: int) -> None:
        self.inner = inner  # repeats of the controller arithmetic, to reach a realistic tick cost
        self.y = 0.0
        self.th = [self.TAU_S / self.GAIN, 1.0 / self.GAIN, 0.0, 0.0]
        self.terms: tuple[float, ...] = (0.0,) * len(TERMS)
        self.alpha = 1.0 - math.exp(-DT / self.TAU_S)
        self.noise = np.random.default_rng(0).normal(0.0, 0.003, 1 << 16).tolist()  # sensor noise, µm

    def tick(self, i: int) -> tuple[float, float, float, float, float]:
        t = i * DT
        w = 2 * math.pi * 100.0
        yd = 1.2 * (1 - math.cos(w * t))
        yd_dot = 1.2 * w * math.sin(w * t)
        y = self.y + self.noise[i & 0xFFFF]
        th = self.th
        u = u_a = u_s1 = u_s2 = s = 0.0
        for _ in range(self.inner):
            s = y - yd  # s = e for a first-order plant
            phi = (yd_dot, yd, 1.0, math.tanh(y))
            u_a = th[0] * phi[0] + th[1] * phi[1] + th[2] + th[3] * phi[3]
            u_s1 = -0.5 * s
            u_s2 = -0.01 * math.tanh(s / 0.01)
            u = u_a + u_s1 + u_s2
            for k in range(4):  # θ̂ update with projection onto [-10, 10]
                v = th[k] - 1e-3 * phi[k] * s * DT
                th[k] = -10.0 if v < -10.0 else (10.0 if v > 10.0 else v)
        self.terms = (u_a, u_s1, u_s2, s)  # as a controller's term_values()
        self.y += self.alpha * (self.GAIN * u - self.y)  # exact discretisation of τ ẏ = g u − y
        return t, u, y, yd, yd_dot


_CPU: list[float] = []  # CPU time of the loop's own thread in the last run_loop, s


def _vcs() -> int:
    """Voluntary context switches of the calling thread (Linux): each is a wait, e.g. for the GIL."""
    try:
        for line in open("/proc/thread-self/status"):
            if line.startswith("voluntary_ctxt_switches"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


_VCS: list[int] = [0]  # voluntary context switches of the loop's thread in the last run_loop


def run_loop(loop: Loop, n: int, rec: Any, paced: bool = False) -> tuple[float, int]:
    """(seconds of loop time, late ticks). rec=None: recording off."""
    late = 0
    v0 = _vcs()
    c0 = time.thread_time()
    t0 = time.perf_counter()
    if rec is None:
        for i in range(n):
            loop.tick(i)
            if paced:
                late += _pace(t0, i)
    else:
        sample = rec.sample  # as procedures.track does
        th = loop.th
        for i in range(n):
            t, u, y, yd, ydd = loop.tick(i)
            sample(t, u, y, y, yd, ydd, loop.terms, th, 0)
            if paced:
                late += _pace(t0, i)
    dt = time.perf_counter() - t0
    _CPU[:] = [time.thread_time() - c0]
    _VCS[:] = [_vcs() - v0]
    return dt, late


def _pace(t0: float, i: int) -> int:
    target = t0 + (i + 1) * DT
    now = time.perf_counter()
    if now > target:
        return 1
    while time.perf_counter() < target:
        pass
    return 0


def _proc_cpu(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _steal_pct(a: list[int], b: list[int]) -> float:
    """Share of the machine's CPU time taken by the hypervisor between two machine_cpu_jiffies()."""
    d = [y - x for x, y in zip(a, b)]
    return 100.0 * d[7] / max(1, sum(d))


def calibrate(target_us: float) -> int:
    """Controller passes for a bare tick of ``target_us`` of CPU time (wall time varies with load)."""
    for inner in range(1, 60):
        run_loop(Loop(inner), 10_000, None)
        if _CPU[0] / 10_000 * 1e6 >= target_us:
            return inner
    return 60


def make_publisher(kind: str, tmp: Path) -> Any:
    """``mcap``, ``rerun``, ``both``: sinks in threads; ``mcap/p``, ``both/p``: in a host process."""
    mcap = functools.partial(McapSink, tmp)
    rrd = functools.partial(RerunSink, save=tmp / "bench.rrd")
    base, _, proc = kind.partition("/")
    sinks = {"none": [], "mcap": [mcap], "rerun": [rrd], "both": [mcap, rrd]}[base]
    return Publisher(sinks, process=proc == "p")


def begin(pub: Publisher) -> Any:
    return pub.begin_run("bench", term_names=TERMS, theta_names=THETA, sample_rate_hz=FS)


def overhead(ticks: int, reps: int, inner: int, tmp: Path) -> None:
    modes = ["off", "null", "none", "mcap", "rerun", "both", "mcap/p", "both/p"]
    load0 = os.getloadavg()[0]
    st0 = machine_cpu_jiffies()
    res: dict[str, list[float]] = {m: [] for m in modes}
    cpu: dict[str, list[float]] = {m: [] for m in modes}
    lost: dict[str, int] = {m: 0 for m in modes}
    pubs = {m: make_publisher(m, tmp) for m in modes if m not in ("off", "null")}
    order_rng = random.Random(1)
    paired: dict[str, list[float]] = {m: [] for m in modes}
    pcpaired: dict[str, list[float]] = {m: [] for m in modes}
    pcpu: dict[str, list[float]] = {m: [] for m in modes}  # CPU of the loop's process, run + close
    hcpu: dict[str, list[float]] = {m: [] for m in modes}  # CPU of the sink-host process
    vcs: dict[str, list[float]] = {m: [] for m in modes}  # loop thread's waits per second
    for _ in range(reps):
        order = modes[:]
        order_rng.shuffle(order)  # no mode always runs right after another
        for m in order:
            loop = Loop(inner)
            host = pubs[m]._host if m in pubs else None
            p0, h0 = time.process_time(), _proc_cpu(host.proc.pid) if host else 0.0
            if m == "off":
                dt, _ = run_loop(loop, ticks, None)
            elif m == "null":
                dt, _ = run_loop(loop, ticks, NullRecorder())
            else:
                rec = begin(pubs[m])
                dt, _ = run_loop(loop, ticks, rec)
                s = rec.close()
                lost[m] += s.lost
            res[m].append(dt / ticks * 1e6)
            vcs[m].append(_VCS[0] / dt)
            cpu[m].append(_CPU[0] / ticks * 1e6)
            pcpu[m].append((time.process_time() - p0) / ticks * 1e6)
            hcpu[m].append(((_proc_cpu(host.proc.pid) if host else 0.0) - h0) / ticks * 1e6)
        for m in modes:  # this rep's cost relative to this rep's recording-off run
            paired[m].append(res[m][-1] / res["off"][-1] - 1)
            pcpaired[m].append(cpu[m][-1] / cpu["off"][-1] - 1)
    for pub in pubs.values():
        pub.close()
    base = statistics.median(res["off"])
    bmin = min(res["off"])
    print(f"\n1. loop overhead ({ticks} ticks x {reps} reps in shuffled order; load average {load0:.2f} before,"
          f" {os.getloadavg()[0]:.2f} after; {_steal_pct(st0, machine_cpu_jiffies()):.0f} % of the machine's CPU time stolen"
          " by the hypervisor).")
    print("   Wall times include every wait for a CPU; on a loaded or oversubscribed machine trust the CPU columns.")
    print("   Wall clock µs/tick: median, best, best vs best off; 'paired': median over reps of (mode / recording")
    print("   off in the same rep) - 1; 'loop CPU': CPU time of the loop's own thread per tick (median) and its")
    print("   paired overhead; 'CPU min+': best loop CPU of the mode against the best with recording off (other")
    print("   processes only ever add CPU time: the least disturbed reps); 'waits/s': the loop thread's voluntary")
    print("   context switches per second (GIL hand-overs).")
    print("   none: a publisher without sinks (the hot path alone); mcap/rerun/both: sinks in threads; /p: in a")
    print("   host process.")
    print(f"   {'mode':<8}{'median':>8}{'best':>8}{'best+':>8}{'paired':>9}{'loop CPU':>10}{'paired':>9}"
          f"{'CPU min+':>10}{'waits/s':>9}{'lost':>6}")
    cmin = min(cpu["off"])
    for m in modes:
        med, best, c = statistics.median(res[m]), min(res[m]), statistics.median(cpu[m])
        pr = statistics.median(paired[m]) * 100
        pc = statistics.median(pcpaired[m]) * 100
        print(f"   {m:<8}{med:>8.2f}{best:>8.2f}{(best / bmin - 1) * 100:>7.1f}%{pr:>8.1f}%"
              f"{c:>10.2f}{pc:>8.1f}%{(min(cpu[m]) / cmin - 1) * 100:>9.1f}%{statistics.median(vcs[m]):>9.0f}{lost[m]:>6}")
    pb = statistics.median(pcpu["off"])
    print("\n   CPU per tick (µs, median; load-robust): all threads of the loop's process over run + close,")
    print("   and the sink-host process. With sinks in threads their work shares the loop's interpreter lock.")
    print(f"   {'mode':<8}{'process':>9}{'overhead':>10}{'min+':>8}{'host':>8}")
    pmin = min(pcpu["off"])
    for m in modes:
        pc, hc = statistics.median(pcpu[m]), statistics.median(hcpu[m])
        print(f"   {m:<8}{pc:>9.2f}{(pc / pb - 1) * 100:>9.1f}%{(min(pcpu[m]) / pmin - 1) * 100:>7.1f}%{hc:>8.2f}")


def real_loop(ticks: int, reps: int, tmp: Path) -> None:
    """The real tracking loop (``procedures.track``: twin:// servo step + ARC + filter), timed
    between its first and last hook call, with recording off and with each sink configuration."""
    from piezo_hil.config import load_config, servo_rate_hz
    from piezo_hil.hal import open_bridge  # type: ignore[attr-defined]
    from piezo_hil.procedures.build import build_controller, build_trajectory, controller_names
    from piezo_hil.procedures.track import track

    cfg = load_config()
    rate = int(servo_rate_hz(cfg))
    traj = build_trajectory(cfg)
    terms, thetas = controller_names(cfg)
    modes = ["off", "none", "mcap", "both", "mcap/p", "both/p"]
    pubs = {m: make_publisher(m, tmp) for m in modes if m != "off"}
    cpu: dict[str, list[float]] = {m: [] for m in modes}
    wall: dict[str, list[float]] = {m: [] for m in modes}
    lost = dict.fromkeys(modes, 0)
    load0, st0 = os.getloadavg()[0], machine_cpu_jiffies()
    order_rng = random.Random(3)
    for _ in range(reps):
        order = modes[:]
        order_rng.shuffle(order)
        for m in order:
            bridge = open_bridge("twin://")
            marks: list[tuple[int, float, float]] = []

            def hook(k: int, n: int) -> None:
                marks.append((k, time.perf_counter(), time.thread_time()))

            rec = None if m == "off" else pubs[m].begin_run("track", term_names=terms, theta_names=thetas,
                                                            sample_rate_hz=rate)
            try:
                track(bridge, build_controller(cfg, traj), traj, rate_hz=rate, duration_s=ticks / rate,
                      initialise=None, rec=rec, hook=hook)
            finally:
                bridge.close()
            if rec is not None:
                lost[m] += rec.close().lost
            (k0, w0, c0), (k1, w1, c1) = marks[0], marks[-1]
            wall[m].append((w1 - w0) / (k1 - k0) * 1e6)
            cpu[m].append((c1 - c0) / (k1 - k0) * 1e6)
    for pub in pubs.values():
        pub.close()
    print(f"\n0. the real loop: procedures.track on twin:// ({cfg.controller.type}, {rate} Hz, {ticks} ticks x {reps}"
          f" reps, shuffled; load {load0:.2f} -> {os.getloadavg()[0]:.2f}, steal {_steal_pct(st0, machine_cpu_jiffies()):.0f} %)")
    print("   µs per tick between the first and last hook call: wall median; CPU of the loop's thread, median and")
    print("   best, and their overheads (paired median; best against best off)")
    print(f"   {'mode':<8}{'wall':>8}{'CPU':>8}{'best':>8}{'paired':>9}{'best+':>8}{'lost':>6}")
    best_off = min(cpu["off"])
    for m in modes:
        pr = statistics.median([a / b - 1 for a, b in zip(cpu[m], cpu["off"])]) * 100
        print(f"   {m:<8}{statistics.median(wall[m]):>8.2f}{statistics.median(cpu[m]):>8.2f}{min(cpu[m]):>8.2f}"
              f"{pr:>8.1f}%{(min(cpu[m]) / best_off - 1) * 100:>7.1f}%{lost[m]:>6}")


def sustained(seconds: float, inner: int, tmp: Path) -> None:
    n = int(seconds * FS)
    _, late_off = run_loop(Loop(inner), n, None, paced=True)
    print(f"\n2. sustained: {n} samples x 15 fields paced at {FS / 1e3:.0f} kHz, MCAP + Rerun"
          f" (late ticks with recording off: {late_off / n * 100:.2f}%)")
    for kind in ("both", "both/p"):
        pub = make_publisher(kind, tmp)
        rec = begin(pub)
        dt, late = run_loop(Loop(inner), n, rec, paced=True)
        t_close = time.perf_counter()
        s = rec.close()
        drain = time.perf_counter() - t_close
        pub.close()
        size = os.path.getsize(s.path) if s.path else 0
        print(f"   {kind:<7} {n / dt:,.0f} samples/s over {dt:.2f} s; lost {s.lost_by_sink}; late ticks"
              f" {late / n * 100:.2f}%; drain at close {drain * 1e3:.0f} ms; MCAP {size / 1e6:.1f} MB ({size / n:.1f} B/sample)")


def end_to_end(tmp: Path, n: int = 500_000) -> None:
    """Samples of 15 fields produced as fast as possible, until every sink has written them."""
    print(f"\n   end to end: {n} samples x 15 fields recorded as fast as the loop can call rec.sample,")
    print("   timed until close() returns (every sample written by every sink)")
    terms = (0.5,) * len(TERMS)
    th = [1.0, 2.0, 3.0, 4.0]
    for kind in ("mcap", "both", "mcap/p", "both/p"):
        pub = make_publisher(kind, tmp)
        rec = begin(pub)
        t0 = time.perf_counter()
        for i in range(n):
            rec.sample(i * DT, 1e-3 * i, 2.0, 3.0, 4.0, 5.0, terms, th, 0)
        s = rec.close()
        dt = time.perf_counter() - t0
        pub.close()
        print(f"   {kind:<7} {n / dt:>10,.0f} samples/s ({n / dt / FS:.1f}x 50 kHz); lost {s.lost_by_sink}")


def capacity(tmp: Path) -> None:
    lay = SampleLayout(TERMS, THETA)
    rng = np.random.default_rng(0)
    n_blocks, bs = 400, 1024
    rows = rng.normal(size=(bs, lay.width))
    rows[:, 6] = 0
    print("\n3. sink capacity (blocks of 1024 samples fed directly to the sink)")
    for name, sink in (("mcap", McapSink(tmp)), ("rerun", RerunSink(save=tmp / "cap.rrd"))):
        info = RunInfo("cap", "0" * 32, lay, time.time_ns(), sample_rate_hz=FS)
        sink.open_run(info)
        t0 = time.perf_counter()
        for k in range(n_blocks):
            r = rows.copy()
            r[:, 0] = (k * bs + np.arange(bs)) * DT
            sink.write_block(SampleBlock(k * bs, r))
        from piezo_hil.telemetry.publisher import RunSummary

        sink.close_run(RunSummary("cap", "", n_blocks * bs, 0, 0, {}, {}, None, 0.0))
        dt = time.perf_counter() - t0
        print(f"   {name:<6}{n_blocks * bs / dt:>14,.0f} samples/s  ({n_blocks * bs / dt / FS:.1f}x the 50 kHz stream)")
    # and the hot path alone: CPU time of the calling thread, best of 7 (robust to load)
    th = [1.0, 2.0, 3.0, 4.0]
    m = 100_000
    for label, terms in (("terms as a tuple", (0.5,) * len(TERMS)), ("terms as a dict", dict.fromkeys(TERMS, 0.5))):
        best = math.inf
        for _ in range(7):
            rec = begin(Publisher([]))
            sample = rec.sample
            c0 = time.thread_time()
            for i in range(m):
                sample(i * DT, 1.0, 2.0, 3.0, 4.0, 5.0, terms, th, 0)
            dt = time.thread_time() - c0
            c0 = time.thread_time()
            for i in range(m):
                i * DT
            dt0 = time.thread_time() - c0
            rec.close()
            best = min(best, (dt - dt0) / m * 1e9)
        print(f"   rec.sample alone (no sinks), {label}: {best:.0f} ns/call (CPU, best of 7)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=40_000)
    ap.add_argument("--reps", type=int, default=12)
    ap.add_argument("--tick-us", type=float, default=16.5, help="target CPU cost of the bare tick (twin step + ARC)")
    ap.add_argument("--paced-s", type=float, default=5.0)
    ap.add_argument("--sections", default="real,overhead,sustained,capacity",
                    help="comma-separated subset of real, overhead, sustained, capacity")
    a = ap.parse_args()
    sections = set(a.sections.split(","))
    inner = calibrate(a.tick_us)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        loop_us = run_loop(Loop(inner), 20_000, None)[0] / 20_000 * 1e6
        cpu_us = _CPU[0] / 20_000 * 1e6
        print(f"bench_telemetry: tick = {inner} controller passes, {cpu_us:.1f} µs CPU, {loop_us:.1f} µs wall bare"
              f" (target {a.tick_us} µs CPU);"
              f" {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
        if "real" in sections:
            real_loop(a.ticks // 2, a.reps, tmp)
        if "overhead" in sections:
            overhead(a.ticks, a.reps, inner, tmp)
        if "sustained" in sections:
            sustained(a.paced_s, 1, tmp)  # the lightest tick, so that the loop itself can keep 50 kHz
            end_to_end(tmp)
        if "capacity" in sections:
            capacity(tmp)


if __name__ == "__main__":
    main()
