#!/usr/bin/env python3
"""Bridge benchmark: servo round trips over every transport, beside the raw link they run on.

    PYTHONPATH=. python scripts/bench_bridge.py                 # everything (a few minutes)
    PYTHONPATH=. python scripts/bench_bridge.py --raw-only      # the raw baseline only
    PYTHONPATH=. python scripts/bench_bridge.py --quick         # shorter runs, no 10 s search

For each transport (in-process, pty, socket, emulated USB) it prints, in one run:

* RAW: 16-byte request / 16-byte response round trips to an echo device over the same link,
  no protocol: the physical limit of that link on this machine;
* SERVO (lockstep and real-time): closed-loop ``servo_step`` round trips per second through the
  Bridge, with latency percentiles, and the ratio to the raw rate;
* REAL-TIME SEARCH (pty and socket): the highest servo rate that runs 10 s with deadline misses
  under 0.1 %.

The pty and socket servers run in their own processes (``python -m firmware_sim serve``), as a
bridge board is another machine. Nothing here is asserted: the figures are printed, and on a
shared 2-core machine they move from run to run.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import struct
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from firmware_sim.echo import EchoDevice, PacedEchoDevice  # noqa: E402
from firmware_sim.testing import serve_pty, serve_tcp  # noqa: E402
from firmware_sim.usb import EmulatedUsbBackend  # noqa: E402
from piezo_hil.hal.transports.base import TransportBase  # noqa: E402
from piezo_hil.hal.transports.direct import DirectTransport  # noqa: E402
from piezo_hil.hal.transports.serial import open_serial  # noqa: E402
from piezo_hil.hal.transports.usb import open_usb  # noqa: E402

RAW_FRAME = bytes(range(16))
TRANSPORTS = ("in-process", "pty", "socket", "usb-emulated")


@dataclass
class Figures:
    """Round-trip figures of one measurement."""

    n: int
    seconds: float
    lat_s: list[float]

    @property
    def rate_hz(self) -> float:
        return self.n / self.seconds if self.seconds > 0 else math.nan

    def pct(self, q: float) -> float:
        if not self.lat_s:
            return math.nan
        s = sorted(self.lat_s)
        return s[min(len(s) - 1, int(round(q / 100.0 * (len(s) - 1))))]

    def row(self) -> str:
        return (f"{self.rate_hz:10.0f}/s  p50 {self.pct(50) * 1e6:7.1f} µs  p99 {self.pct(99) * 1e6:7.1f} µs  "
                f"max {max(self.lat_s) * 1e6:8.1f} µs  (n={self.n})")


def _read_n(t: TransportBase, n: int, timeout_s: float = 2.0) -> bytes:
    got = b""
    deadline = time.perf_counter() + timeout_s
    while len(got) < n:
        chunk = t.read(max(0.0, deadline - time.perf_counter()))
        if not chunk and time.perf_counter() > deadline:
            raise TimeoutError(f"echo answered {len(got)} of {n} bytes")
        got += chunk
    return got


def raw_round_trips(t: TransportBase, seconds: float, warmup: int = 200) -> Figures:  # noqa: D401
    """16-byte request/response round trips for ``seconds``."""
    for _ in range(warmup):
        t.write(RAW_FRAME)
        _read_n(t, len(RAW_FRAME))
    lat: list[float] = []
    clock = time.perf_counter
    start = clock()
    end = start + seconds
    now = start
    while now < end:
        t0 = clock()
        t.write(RAW_FRAME)
        got = _read_n(t, 16)
        now = clock()
        lat.append(now - t0)
        if got != RAW_FRAME:
            raise RuntimeError(f"echo corrupted the frame: {got!r}")
    return Figures(len(lat), now - start, lat)


@contextmanager
def raw_link(name: str) -> Iterator[TransportBase]:
    """An open transport to an echo device over the named link."""
    if name == "in-process":
        t: TransportBase = DirectTransport(EchoDevice())
        try:
            yield t
        finally:
            t.close()
    elif name in ("pty", "socket"):
        serve = serve_pty if name == "pty" else serve_tcp
        with serve(echo=True) as srv:
            t = open_serial(srv.url)
            try:
                yield t
            finally:
                t.close()
    elif name == "usb-emulated":
        t = open_usb("usb://1209:0001", backend=EmulatedUsbBackend(EchoDevice()))
        try:
            yield t
        finally:
            t.close()
    else:
        raise ValueError(name)


def bench_raw(seconds: float) -> dict[str, Figures]:
    print(f"\nRAW link, 16-byte request/response to an echo device, {seconds:g} s each")
    out: dict[str, Figures] = {}
    for name in TRANSPORTS:
        with raw_link(name) as t:
            out[name] = raw_round_trips(t, seconds)
        print(f"  {name:13s} {out[name].row()}")
    return out


_SAMPLE = struct.Struct("<IIQ")
RATE_LADDER_HZ = (500, 1000, 2000, 3000, 4000, 5000, 6000, 8000, 10000, 12500, 15000, 20000, 25000)
SERVO_LADDER_HZ = tuple(r for r in RATE_LADDER_HZ if r >= 1000)  # the bridge's lowest rate is 1 kHz
MISS_LIMIT = 0.001  # deadline misses under 0.1 %


@dataclass
class PacedResult:
    rate_hz: float
    ticks: int
    misses: int
    lat_s: list[float]  # sample arrival -> answer written

    @property
    def miss_fraction(self) -> float:
        return self.misses / self.ticks if self.ticks else math.nan

    @property
    def ok(self) -> bool:
        return self.ticks > 0 and self.miss_fraction < MISS_LIMIT


def raw_paced(t: TransportBase, rate_hz: float, seconds: float) -> PacedResult:
    """Answer a PacedEchoDevice's samples for ``seconds``; the device counts the late answers."""
    t.write(_SAMPLE.pack(0, 0, 0))  # starts the device's clock
    buf = b""
    seq = misses = 0
    lat: list[float] = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        chunk = t.read(1.0)
        if not chunk:
            raise TimeoutError(f"paced echo at {rate_hz:g} Hz sent nothing for 1 s")
        t_in = time.perf_counter()
        buf += chunk
        n = len(buf) // 16
        if n == 0:
            continue
        seq, misses, _ = _SAMPLE.unpack_from(buf, (n - 1) * 16)  # answer only the newest sample
        buf = buf[n * 16:]
        t.write(_SAMPLE.pack(seq, 0, 0))
        lat.append(time.perf_counter() - t_in)
    return PacedResult(rate_hz, seq, misses, lat)


@contextmanager
def paced_link(name: str, rate_hz: float) -> Iterator[TransportBase]:
    """An open transport to a PacedEchoDevice at ``rate_hz`` over the named link."""
    if name == "in-process":
        t: TransportBase = DirectTransport(PacedEchoDevice(rate_hz))
        try:
            yield t
        finally:
            t.close()
    elif name in ("pty", "socket"):
        serve = serve_pty if name == "pty" else serve_tcp
        with serve(paced_echo_hz=rate_hz) as srv:
            t = open_serial(srv.url)
            try:
                yield t
            finally:
                t.close()
    elif name == "usb-emulated":
        t = open_usb("usb://1209:0001", backend=EmulatedUsbBackend(PacedEchoDevice(rate_hz)))
        try:
            yield t
        finally:
            t.close()
    else:
        raise ValueError(name)


def search_rate(run: Callable[[float], PacedResult], label: str, ladder: tuple[int, ...] = RATE_LADDER_HZ) -> float:
    """Climb the rate ladder until a run misses 0.1 % or more; return the highest rate that passed."""
    best = 0.0
    for rate in ladder:
        res = run(rate)
        verdict = "ok" if res.ok else "FAIL"
        print(f"    {label:13s} {rate:6d} Hz: {res.misses:6d} misses / {res.ticks:7d} ticks "
              f"({100 * res.miss_fraction:6.3f} %) {verdict}", flush=True)
        if not res.ok:
            break
        best = rate
    return best


def _rate_text(rate_hz: float, ladder: tuple[int, ...] = RATE_LADDER_HZ) -> str:
    return f"{rate_hz:.0f} Hz" if rate_hz > 0 else f"none (not even {ladder[0]} Hz)"


def bench_raw_paced(seconds: float, names: tuple[str, ...]) -> dict[str, float]:
    print(f"\nRAW real-time ceiling: paced 16-byte samples answered by the host, {seconds:g} s per rate, "
          f"pass = misses < {100 * MISS_LIMIT:g} %")
    out: dict[str, float] = {}
    for name in names:
        def run(rate: float, name: str = name) -> PacedResult:
            with paced_link(name, rate) as t:
                return raw_paced(t, rate, seconds)
        out[name] = search_rate(run, name)
        print(f"  {name:13s} highest raw rate with < 0.1 % misses: {_rate_text(out[name])}", flush=True)
    return out


# ------------------------------------------------------------------------------------ servo
SERVO_RATE_LOCKSTEP_HZ = 20_000  # the device's virtual sample rate in lockstep (it does not pace)
OVERHEAD_US: dict[str, float] = {}  # in-process HAL/firmware cost per tick, filled by bench_servo_lockstep


def _servo_config(rate_hz: int) -> object:
    from piezo_hil.hal import BridgeConfig

    # watchdog long enough for a stalled host to be a deadline fault, not a watchdog one
    return BridgeConfig(sample_rate_hz=rate_hz, u_min_v=-2.0, u_max_v=10.0, watchdog_s=2.0, safe_v=0.0,
                        safe_ramp_s=0.01, max_deadline_misses=65535, report_truth=False)


@contextmanager
def servo_bridge(name: str, realtime: bool, seed: int = 1, rt_priority: int | None = None) -> Iterator[object]:
    """An open Bridge to the emulated firmware over the named transport."""
    from piezo_hil.hal import open_bridge

    rt = "1" if realtime else "0"
    if name == "in-process":
        # twin:// is lockstep only; its framed twin (same firmware, in-process loop transport) paces
        url = f"twin+framed://?seed={seed}&realtime=1" if realtime else f"twin://?seed={seed}"
        b = open_bridge(url)
        try:
            yield b
        finally:
            b.close()
    elif name in ("pty", "socket"):
        serve = serve_pty if name == "pty" else serve_tcp
        with serve(seed=seed, realtime=realtime, rt_priority=rt_priority) as srv:
            b = open_bridge(srv.url)
            try:
                yield b
            finally:
                b.close()
    elif name == "usb-emulated":
        b = open_bridge(f"usb://1209:0001?emulated=1&seed={seed}&realtime={rt}")
        try:
            yield b
        finally:
            b.close()
    else:
        raise ValueError(name)


def _servo_loop(b: object, seconds: float, max_ticks: int | None = None) -> tuple[Figures, int, int]:
    """Run a proportional servo for ``seconds``; returns (figures, ticks, misses seen in flags)."""
    from piezo_hil.protocol.messages import SampleFlag

    missed_flag = int(SampleFlag.MISSED)
    s = b.servo_begin()  # type: ignore[attr-defined]
    lat: list[float] = []
    misses = 0
    y_ref = 3.0
    clock = time.perf_counter
    start = clock()
    end = start + seconds
    now = start
    n = 0
    while now < end and (max_ticks is None or n < max_ticks):
        u = 2.5 + 0.3 * (y_ref - s.y_um)  # a plant-dependent answer (a P controller)
        t0 = clock()
        s = b.servo_step(u)  # type: ignore[attr-defined]
        now = clock()
        lat.append(now - t0)
        if s.flags & missed_flag:
            misses += 1
        n += 1
    b.servo_end()  # type: ignore[attr-defined]
    return Figures(n, now - start, lat), n, misses


def twin_step_cost_s(n: int = 20000) -> float:
    """Median seconds per ``Twin.step`` (the plant physics alone), timed call by call like servo_step."""
    from firmware_sim.twin import Twin

    twin = Twin("p753_e501", sample_rate_hz=SERVO_RATE_LOCKSTEP_HZ, seed=1)
    code = 1 << 15
    clock = time.perf_counter
    lat: list[float] = []
    for k in range(n):
        t0 = clock()
        twin.step(code + (k & 255))
        lat.append(clock() - t0)
    return Figures(n, 1.0, lat).pct(50)


def bench_servo_lockstep(seconds: float, raw: dict[str, Figures]) -> dict[str, Figures]:
    print(f"\nSERVO, lockstep (virtual time at {SERVO_RATE_LOCKSTEP_HZ} Hz): closed-loop servo_step round trips, "
          f"{seconds:g} s each, beside the raw rate of the same link")
    out: dict[str, Figures] = {}
    for name in TRANSPORTS:
        with servo_bridge(name, realtime=False) as b:
            b.configure(_servo_config(SERVO_RATE_LOCKSTEP_HZ))  # type: ignore[attr-defined]
            b.arm()  # type: ignore[attr-defined]
            _servo_loop(b, 0.2)  # warm up
            fig, _, _ = _servo_loop(b, seconds)
            b.disarm()  # type: ignore[attr-defined]
        out[name] = fig
        ratio = fig.rate_hz / raw[name].rate_hz if name in raw else math.nan
        per_tick_us = 1e6 / fig.rate_hz
        extra = ""
        if name == "in-process":
            phys_us = twin_step_cost_s() * 1e6
            tick_us = fig.pct(50) * 1e6
            OVERHEAD_US["in-process"] = tick_us - phys_us
            extra = (f"  median tick {tick_us:.1f} µs = twin physics {phys_us:.1f} µs + HAL/firmware "
                     f"{tick_us - phys_us:.1f} µs (mean {per_tick_us:.1f} µs)")
        print(f"  {name:13s} {fig.row()}  {100 * ratio:5.1f} % of raw{extra}", flush=True)
    return out


def servo_realtime(name: str, rate_hz: int, seconds: float, rt_priority: int | None = None) -> PacedResult:
    """Run the servo in real-time mode at ``rate_hz`` for ``seconds``; misses from the firmware's counter."""
    with servo_bridge(name, realtime=True, rt_priority=rt_priority) as b:
        b.configure(_servo_config(rate_hz))  # type: ignore[attr-defined]
        b.arm()  # type: ignore[attr-defined]
        st0 = b.status()  # type: ignore[attr-defined]
        fig, n, _ = _servo_loop(b, seconds)
        st1 = b.status()  # type: ignore[attr-defined]
        b.disarm()  # type: ignore[attr-defined]
    misses = st1.deadline_misses - st0.deadline_misses
    ticks = max(n, (st1.tick - st0.tick) & 0xFFFFFFFF)
    return PacedResult(rate_hz, ticks, misses, fig.lat_s)


def bench_servo_realtime(seconds: float, rate_hz: int, rt_priority: int | None) -> None:
    print(f"\nSERVO, real-time (wall-clock ticks at {rate_hz} Hz), {seconds:g} s each: answered ticks per second, "
          "servo_step duration (mostly the wait for the next tick), deadline misses")
    for name in TRANSPORTS:
        res = servo_realtime(name, rate_hz, seconds, rt_priority)
        fig = Figures(len(res.lat_s), seconds, res.lat_s)
        print(f"  {name:13s} {fig.row()}  misses {res.misses}/{res.ticks} ({100 * res.miss_fraction:.3f} %)",
              flush=True)


def bench_servo_search(seconds: float, names: tuple[str, ...], rt_priority: int | None) -> dict[str, float]:
    print(f"\nSERVO real-time search: highest rate running {seconds:g} s with deadline misses < "
          f"{100 * MISS_LIMIT:g} % (firmware's counter)")
    out: dict[str, float] = {}
    for name in names:
        out[name] = search_rate(lambda rate, name=name: servo_realtime(name, rate, seconds, rt_priority), name,
                                SERVO_LADDER_HZ)
        print(f"  {name:13s} highest servo rate with < 0.1 % misses: {_rate_text(out[name], SERVO_LADDER_HZ)}",
              flush=True)
    return out


def _bridge_available() -> Callable[..., object] | None:
    try:
        from piezo_hil.hal import open_bridge  # type: ignore[attr-defined]
    except ImportError:
        return None
    return open_bridge


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each throughput run (s)")
    ap.add_argument("--raw-only", action="store_true", help="only the raw link baseline")
    ap.add_argument("--quick", action="store_true", help="1 s runs and 2 s real-time search steps")
    ap.add_argument("--search-seconds", type=float, default=10.0, help="length of each real-time search run (s)")
    ap.add_argument("--no-search", action="store_true", help="skip the rate searches")
    ap.add_argument("--rt-rate", type=int, default=2000, help="servo rate of the real-time comparison (Hz)")
    ap.add_argument("--rt", type=int, default=None, metavar="PRIO",
                    help="run the host loop and the servers under SCHED_FIFO PRIO, as a real-time bench would "
                         "(needs root or CAP_SYS_NICE)")
    args = ap.parse_args(argv)
    seconds = 1.0 if args.quick else args.seconds
    print(f"bench_bridge on {platform.node()} ({os.cpu_count()} cores, Python {platform.python_version()}), "
          f"load average {os.getloadavg()[0]:.2f}: figures are noisy when the machine is shared")
    if args.rt is not None:
        from firmware_sim.__main__ import set_realtime_priority

        why = set_realtime_priority(args.rt)
        print(f"host loop under SCHED_FIFO {args.rt}" + (f": FAILED ({why})" if why else "; servers too"))
    search_s = 2.0 if args.quick else args.search_seconds
    raw = bench_raw(seconds)
    if not args.no_search:
        bench_raw_paced(search_s, ("pty", "socket"))
    if args.raw_only:
        return 0
    if _bridge_available() is None:
        print("\nSERVO: the Bridge (piezo_hil.hal.open_bridge) is not available in this tree; raw baseline only")
        return 0
    servo = bench_servo_lockstep(seconds, raw)
    bench_servo_realtime(seconds, args.rt_rate, args.rt)
    best = bench_servo_search(search_s, ("pty", "socket"), args.rt) if not args.no_search else {}
    print("\nAGAINST THE GOALS (issue 3)")
    overhead_us = OVERHEAD_US["in-process"]
    print(f"  in-process protocol+HAL overhead per tick <= 10 µs: about {overhead_us:.1f} µs (median tick minus "
          f"median twin.step; scripts/bench_protocol.py measures it more carefully)")
    for name in ("pty", "socket"):
        ratio = servo[name].rate_hz / raw[name].rate_hz
        print(f"  {name:6s} lockstep servo >= 50 % of raw: {100 * ratio:.0f} % ({'met' if ratio >= 0.5 else 'NOT met'})")
    for name, rate in best.items():
        print(f"  {name:6s} real-time >= 2 kHz for {search_s:g} s with < 0.1 % misses: {_rate_text(rate, SERVO_LADDER_HZ)} "
              f"({'met' if rate >= 2000 else 'NOT met'})")
    print(f"  load average at the end: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
