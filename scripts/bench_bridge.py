#!/usr/bin/env python3
"""Bridge benchmark: servo round trips over every transport, beside the raw link they run on.

    PYTHONPATH=. python scripts/bench_bridge.py                 # everything (a few minutes)
    PYTHONPATH=. python scripts/bench_bridge.py --best          # the documented real-time settings
    PYTHONPATH=. python scripts/bench_bridge.py --raw-only      # the raw baseline only
    PYTHONPATH=. python scripts/bench_bridge.py --lockstep-only --rt 10 --pin --gc-off
    PYTHONPATH=. python scripts/bench_bridge.py --timer-only --rt 10   # a bare timer loop's lateness
    PYTHONPATH=. python scripts/bench_bridge.py --quick         # shorter runs, 2 s search steps

Process settings (host and servers alike): ``--rt PRIO`` (SCHED_FIFO), ``--pin`` (host CPU 0,
servers CPU 1), ``--gc-off``, ``--spin-us`` (servers poll without sleeping before each tick and
after each input), ``--host-spin-us`` (the host transport's ``spin_us``); ``--best`` is
``--rt 10 --pin --gc-off --spin-us 300``. The raw baseline always runs with the same settings and
the same host transport as the servo it is compared with.

For each transport (in-process, pty, socket, emulated USB) it prints, in one run:

* RAW: 16-byte request / 16-byte response round trips to an echo device over the same link,
  no protocol: the physical limit of that link on this machine;
* SERVO (lockstep and real-time): closed-loop ``servo_step`` round trips per second through the
  Bridge, with latency percentiles, the ratio to the raw rate (pty and socket: raw and servo runs
  alternate, median of ``--rounds``), and the CPU each side spends per round trip;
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
from piezo_hil.hal.rt import machine_cpu_jiffies  # noqa: E402
from piezo_hil.hal.transports.base import TransportBase  # noqa: E402
from piezo_hil.hal.transports.direct import DirectTransport  # noqa: E402
from piezo_hil.hal.transports.serial import open_serial  # noqa: E402
from piezo_hil.hal.transports.usb import open_usb  # noqa: E402

RAW_FRAME = bytes(range(16))
TRANSPORTS = ("in-process", "pty", "socket", "usb-emulated")


@dataclass
class RunSettings:
    """How the host and the server processes are run (bench options, printed in the header)."""

    rt_priority: int | None = None   # SCHED_FIFO priority of host and servers
    pin: bool = False                # host on CPU 0, servers on CPU 1
    gc_off: bool = False             # gc frozen and off in host and servers
    spin_us: float = 0.0             # servers poll without sleeping this long before a real-time tick
    host_spin_us: float = 0.0        # host transport polls this long without sleeping before each read

    def url(self, url: str) -> str:
        """A server's URL with the host transport's options."""
        if self.host_spin_us <= 0:
            return url
        return f"{url}{'&' if '?' in url else '?'}spin_us={self.host_spin_us:g}"

    def server_args(self) -> list[str]:
        out: list[str] = []
        if self.pin:
            out += ["--pin", "1"]
        if self.gc_off:
            out.append("--gc-off")
        if self.spin_us > 0:
            out += ["--spin-us", f"{self.spin_us:g}"]
        return out


RUN = RunSettings()


def server_cpu_s(pid: int | None) -> float:
    """CPU time (s) a process has run so far, from /proc/PID/schedstat (ns resolution); nan if unknown."""
    if pid is None:
        return math.nan
    try:
        with open(f"/proc/{pid}/schedstat") as f:
            return int(f.read().split()[0]) * 1e-9
    except (OSError, ValueError, IndexError):
        return math.nan


@dataclass
class CpuSplit:
    """CPU µs per round trip on each side, beside the wall-clock µs per round trip."""

    host_us: float
    device_us: float
    wall_us: float

    def text(self) -> str:
        other = self.wall_us - self.host_us - (self.device_us if math.isfinite(self.device_us) else 0.0)
        dev = f"{self.device_us:5.1f}" if math.isfinite(self.device_us) else "    -"
        rest = (f"rest (kernel wake-ups, waiting) {other:5.1f} µs" if other >= 0 else
                f"the two sides overlap by {-other:5.1f} µs (a socket send wakes the peer before it returns)")
        return (f"per round trip: host CPU {self.host_us:5.1f} µs, device CPU {dev} µs, {rest}, "
                f"of {self.wall_us:5.1f} µs wall clock")


@contextmanager
def cpu_split(n_ref: list[int], wall_ref: list[float], pid: int | None, out: list[CpuSplit]) -> Iterator[None]:
    """Measure host thread CPU and the server's CPU over a block; n and wall seconds come from the block."""
    h0, d0 = time.thread_time(), server_cpu_s(pid)
    yield
    h1, d1 = time.thread_time(), server_cpu_s(pid)
    n = max(1, n_ref[0])
    out.append(CpuSplit((h1 - h0) / n * 1e6, (d1 - d0) / n * 1e6, wall_ref[0] / n * 1e6))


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


def pyserial_round_trips(url: str, seconds: float, warmup: int = 200) -> Figures:
    """The same echo round trip through pyserial's own API: ``Serial.write`` and ``Serial.read(16)``.

    For comparison only: the HAL does not read through ``Serial.read`` (a select + read loop per
    call with its own timeout handling) but through the port's file descriptor (``transports/serial.py``).
    """
    import serial

    from piezo_hil.hal.transports.serial import _split_native

    if url.startswith("socket://"):
        port = serial.serial_for_url(url, timeout=2.0)
        import socket as _socket

        port._socket.setsockopt(_socket.IPPROTO_TCP, _socket.TCP_NODELAY, 1)
    else:
        path, _ = _split_native(url)
        port = serial.serial_for_url(path, timeout=2.0, baudrate=115200)
    try:
        for _ in range(warmup):
            port.write(RAW_FRAME)
            port.read(16)
        lat: list[float] = []
        clock = time.perf_counter
        start = now = clock()
        end = start + seconds
        while now < end:
            t0 = clock()
            port.write(RAW_FRAME)
            got = port.read(16)
            now = clock()
            lat.append(now - t0)
            if got != RAW_FRAME:
                raise RuntimeError(f"echo corrupted the frame: {got!r}")
        return Figures(len(lat), now - start, lat)
    finally:
        port.close()


@contextmanager
def raw_link(name: str) -> Iterator[tuple[TransportBase, object]]:
    """An open transport to an echo device over the named link, and the server handle (or None)."""
    if name == "in-process":
        t: TransportBase = DirectTransport(EchoDevice())
        try:
            yield t, None
        finally:
            t.close()
    elif name in ("pty", "socket"):
        serve = serve_pty if name == "pty" else serve_tcp
        with serve(echo=True, rt_priority=RUN.rt_priority, extra=RUN.server_args()) as srv:
            t = open_serial(RUN.url(srv.url))
            try:
                yield t, srv
            finally:
                t.close()
    elif name == "usb-emulated":
        t = open_usb("usb://1209:0001", backend=EmulatedUsbBackend(EchoDevice()))
        try:
            yield t, None
        finally:
            t.close()
    else:
        raise ValueError(name)


def _pid(srv: object) -> int | None:
    return getattr(srv, "pid", None)


def raw_once(name: str, seconds: float) -> tuple[Figures, CpuSplit]:
    """One raw run over a fresh server, with the CPU split."""
    with raw_link(name) as (t, srv):
        raw_round_trips(t, 0.1)
        n: list[int] = [0]
        wall: list[float] = [0.0]
        cs: list[CpuSplit] = []
        with cpu_split(n, wall, _pid(srv), cs):
            fig = raw_round_trips(t, seconds, warmup=0)
            n[0], wall[0] = fig.n, fig.seconds
    return fig, cs[0]


def bench_raw(seconds: float) -> dict[str, Figures]:
    print(f"\nRAW link, 16-byte request/response to an echo device, {seconds:g} s each, through the HAL's "
          "transport (os.read/os.write on the descriptor pyserial opened; socket: recv/sendall)")
    out: dict[str, Figures] = {}
    for name in TRANSPORTS:
        fig, cs = raw_once(name, seconds)
        out[name] = fig
        print(f"  {name:13s} {fig.row()}")
        if name in ("pty", "socket"):
            print(f"  {'':13s} {cs.text()}")
    for name in ("pty", "socket"):
        with raw_link(name) as (_t, srv):
            _t.close()   # the echo server serves one host at a time: pyserial opens it anew
            time.sleep(0.05)
            fig = pyserial_round_trips(srv.url, seconds)  # type: ignore[attr-defined]
        print(f"  {name + ' (pyserial)':13s} {fig.row()}  through Serial.write/Serial.read(16), for comparison")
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


LATENESS_NOTES: list[str] = []   # the servers' own tick lateness, one line per real-time run


def _server_lateness(srv: object) -> str:
    """After the host closed the link: the server's log line with its poll lateness percentiles."""
    if srv is None:
        return ""
    srv.wait_log("poll lateness", 3.0)  # type: ignore[attr-defined]
    lines = [ln for ln in srv.log().splitlines() if "poll lateness" in ln]  # type: ignore[attr-defined]
    return lines[-1].split("; ", 1)[-1] if lines else ""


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
        with serve(paced_echo_hz=rate_hz, rt_priority=RUN.rt_priority, extra=RUN.server_args()) as srv:
            t = open_serial(RUN.url(srv.url))
            try:
                yield t
            finally:
                t.close()
                LATENESS_NOTES.append(f"raw {name} {rate_hz:g} Hz: {_server_lateness(srv)}")
    elif name == "usb-emulated":
        t = open_usb("usb://1209:0001", backend=EmulatedUsbBackend(PacedEchoDevice(rate_hz)))
        try:
            yield t
        finally:
            t.close()
    else:
        raise ValueError(name)


def _busy_text(a: list[int], b: list[int]) -> str:
    d = [y - x for x, y in zip(a, b)]
    total = sum(d) or 1
    return f"machine during the run: busy {100 * (total - d[3] - d[4]) / total:.0f} %, steal {100 * d[7] / total:.2f} %"


def search_rate(run: Callable[[float], PacedResult], label: str, ladder: tuple[int, ...] = RATE_LADDER_HZ) -> float:
    """Climb the rate ladder until a run misses 0.1 % or more; return the highest rate that passed."""
    best = 0.0
    for rate in ladder:
        st0 = machine_cpu_jiffies()
        res = run(rate)
        st1 = machine_cpu_jiffies()
        verdict = "ok" if res.ok else "FAIL"
        note = LATENESS_NOTES[-1].split(": ", 1)[-1] if LATENESS_NOTES else ""
        print(f"    {label:13s} {rate:6d} Hz: {res.misses:6d} misses / {res.ticks:7d} ticks "
              f"({100 * res.miss_fraction:6.3f} %) {verdict}  {_busy_text(st0, st1)}\n"
              f"    {'':13s} device {note}", flush=True)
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
def servo_bridge(name: str, realtime: bool, seed: int = 1) -> Iterator[tuple[object, object]]:
    """An open Bridge to the emulated firmware over the named transport, and the server handle (or None)."""
    from piezo_hil.hal import open_bridge

    rt = "1" if realtime else "0"
    if name == "in-process":
        # twin:// is lockstep only; its framed twin (same firmware, in-process loop transport) paces
        url = f"twin+framed://?seed={seed}&realtime=1" if realtime else f"twin://?seed={seed}"
        b = open_bridge(url)
        try:
            yield b, None
        finally:
            b.close()
    elif name in ("pty", "socket"):
        serve = serve_pty if name == "pty" else serve_tcp
        with serve(seed=seed, realtime=realtime, rt_priority=RUN.rt_priority, extra=RUN.server_args()) as srv:
            b = open_bridge(RUN.url(srv.url))
            try:
                yield b, srv
            finally:
                b.close()
                if realtime:
                    LATENESS_NOTES.append(f"servo {name}: {_server_lateness(srv)}")
    elif name == "usb-emulated":
        b = open_bridge(f"usb://1209:0001?emulated=1&seed={seed}&realtime={rt}")
        try:
            yield b, None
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


def servo_once(name: str, seconds: float) -> tuple[Figures, CpuSplit]:
    """One lockstep servo run over a fresh server, with the CPU split."""
    with servo_bridge(name, realtime=False) as (b, srv):
        b.configure(_servo_config(SERVO_RATE_LOCKSTEP_HZ))  # type: ignore[attr-defined]
        b.arm()  # type: ignore[attr-defined]
        _servo_loop(b, 0.2)  # warm up
        n: list[int] = [0]
        wall: list[float] = [0.0]
        cs: list[CpuSplit] = []
        with cpu_split(n, wall, _pid(srv), cs):
            fig, _, _ = _servo_loop(b, seconds)
            n[0], wall[0] = fig.n, fig.seconds
        b.disarm()  # type: ignore[attr-defined]
    return fig, cs[0]


def _median_fig(figs: list[Figures]) -> Figures:
    return sorted(figs, key=lambda f: f.rate_hz)[len(figs) // 2]


def bench_servo_lockstep(seconds: float, raw: dict[str, Figures], rounds: int) -> dict[str, tuple[Figures, Figures]]:
    """Lockstep servo beside the raw echo of the same link, in alternating rounds (median of each)."""
    print(f"\nSERVO, lockstep (virtual time at {SERVO_RATE_LOCKSTEP_HZ} Hz): closed-loop servo_step round trips, "
          f"{seconds:g} s each, {rounds} rounds alternating raw and servo on the same link (median round shown)")
    out: dict[str, tuple[Figures, Figures]] = {}
    for name in TRANSPORTS:
        if name in ("pty", "socket"):
            raws: list[Figures] = []
            servos: list[Figures] = []
            splits: list[tuple[CpuSplit, CpuSplit]] = []
            for _ in range(rounds):
                rf, rcs = raw_once(name, seconds)
                sf, scs = servo_once(name, seconds)
                raws.append(rf)
                servos.append(sf)
                splits.append((rcs, scs))
            rfig, fig = _median_fig(raws), _median_fig(servos)
            ratios = sorted(sv.rate_hz / rw.rate_hz for rw, sv in zip(raws, servos))
            rcs, scs = splits[servos.index(fig)]
        else:
            fig, scs = servo_once(name, seconds)
            rfig, rcs = raw[name], None
            ratios = [fig.rate_hz / rfig.rate_hz]
        out[name] = (rfig, fig)
        ratio = fig.rate_hz / rfig.rate_hz
        extra = ""
        if name == "in-process":
            phys_us = twin_step_cost_s() * 1e6
            tick_us = fig.pct(50) * 1e6
            OVERHEAD_US["in-process"] = tick_us - phys_us
            extra = (f"  median tick {tick_us:.1f} µs = twin physics {phys_us:.1f} µs + HAL/firmware "
                     f"{tick_us - phys_us:.1f} µs (mean {1e6 / fig.rate_hz:.1f} µs)")
        print(f"  {name:13s} servo {fig.row()}  {100 * ratio:5.1f} % of raw{extra}", flush=True)
        if name in ("pty", "socket"):
            print(f"  {'':13s} raw   {rfig.row()}")
            print(f"  {'':13s} servo/raw per round: " + ", ".join(f"{100 * r:.0f} %" for r in ratios))
            print(f"  {'':13s} raw   {rcs.text()}")  # type: ignore[union-attr]
            print(f"  {'':13s} servo {scs.text()}")
    return out


def servo_realtime(name: str, rate_hz: int, seconds: float) -> PacedResult:
    """Run the servo in real-time mode at ``rate_hz`` for ``seconds``; misses from the firmware's counter."""
    with servo_bridge(name, realtime=True) as (b, _srv):
        b.configure(_servo_config(rate_hz))  # type: ignore[attr-defined]
        b.arm()  # type: ignore[attr-defined]
        st0 = b.status()  # type: ignore[attr-defined]
        fig, n, _ = _servo_loop(b, seconds)
        st1 = b.status()  # type: ignore[attr-defined]
        b.disarm()  # type: ignore[attr-defined]
    misses = st1.deadline_misses - st0.deadline_misses
    ticks = max(n, (st1.tick - st0.tick) & 0xFFFFFFFF)
    return PacedResult(rate_hz, ticks, misses, fig.lat_s)


def bench_servo_realtime(seconds: float, rate_hz: int) -> None:
    print(f"\nSERVO, real-time (wall-clock ticks at {rate_hz} Hz), {seconds:g} s each: answered ticks per second, "
          "servo_step duration (mostly the wait for the next tick), deadline misses")
    for name in TRANSPORTS:
        LATENESS_NOTES.clear()
        res = servo_realtime(name, rate_hz, seconds)
        fig = Figures(len(res.lat_s), seconds, res.lat_s)
        note = LATENESS_NOTES[-1].split(": ", 1)[-1] if LATENESS_NOTES else ""
        print(f"  {name:13s} {fig.row()}  misses {res.misses}/{res.ticks} ({100 * res.miss_fraction:.3f} %)"
              + (f"\n  {'':13s} device {note}" if note else ""), flush=True)


def bench_servo_search(seconds: float, names: tuple[str, ...]) -> dict[str, float]:
    print(f"\nSERVO real-time search: highest rate running {seconds:g} s with deadline misses < "
          f"{100 * MISS_LIMIT:g} % (firmware's counter)")
    out: dict[str, float] = {}
    for name in names:
        out[name] = search_rate(lambda rate, name=name: servo_realtime(name, rate, seconds), name,
                                SERVO_LADDER_HZ)
        print(f"  {name:13s} highest servo rate with < 0.1 % misses: {_rate_text(out[name], SERVO_LADDER_HZ)}",
              flush=True)
    return out


def timer_lateness(seconds: float, period_s: float, spin_s: float) -> list[float]:
    """How late a bare periodic loop in this process wakes: select() sleep, optionally a spin at the end."""
    import select as _select

    clock = time.monotonic
    nxt = clock() + period_s
    end = nxt + seconds
    late: list[float] = []
    while nxt < end:
        w = nxt - clock() - spin_s
        if w > 0:
            _select.select([], [], [], w)
        while spin_s > 0 and clock() < nxt:
            pass
        now = clock()
        late.append(now - nxt)
        nxt += period_s
        while nxt < now:
            nxt += period_s
    return late


def bench_timer(seconds: float, period_s: float = 500e-6) -> None:
    print(f"\nTIMER: wake-up lateness of a bare {1 / period_s:g} Hz loop in the host process (its settings above), "
          f"{seconds:g} s each")
    for spin_us in (0.0, 150.0):
        a = machine_cpu_jiffies()
        lat = sorted(timer_lateness(seconds, period_s, spin_us * 1e-6))
        b = machine_cpu_jiffies()
        n = len(lat)

        def p(q: float) -> float:
            return lat[min(n - 1, int(q * n))] * 1e6

        over = sum(1 for x in lat if x > period_s)
        how = "select() sleep" if spin_us == 0 else f"sleep, then spin the last {spin_us:g} µs"
        print(f"  {how:34s} p50 {p(0.5):6.1f} µs  p99 {p(0.99):7.1f} µs  p99.9 {p(0.999):7.1f} µs  "
              f"max {lat[-1] * 1e6:8.1f} µs; later than one period: {over}/{n} ({100 * over / n:.3f} %)  "
              f"{_busy_text(a, b)}", flush=True)


def _bridge_available() -> Callable[..., object] | None:
    try:
        from piezo_hil.hal import open_bridge  # type: ignore[attr-defined]
    except ImportError:
        return None
    return open_bridge


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each throughput run (s)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="lockstep pty/socket: alternating raw/servo rounds, the median is reported")
    ap.add_argument("--raw-only", action="store_true", help="only the raw link baseline")
    ap.add_argument("--lockstep-only", action="store_true", help="only the raw baseline and the lockstep servo")
    ap.add_argument("--realtime-only", action="store_true", help="only the real-time runs and searches")
    ap.add_argument("--timer-only", action="store_true", help="only the bare timer-loop lateness (no link)")
    ap.add_argument("--quick", action="store_true", help="1 s runs and 2 s real-time search steps")
    ap.add_argument("--search-seconds", type=float, default=10.0, help="length of each real-time search run (s)")
    ap.add_argument("--no-search", action="store_true", help="skip the rate searches")
    ap.add_argument("--rt-rate", type=int, default=2000, help="servo rate of the real-time comparison (Hz)")
    ap.add_argument("--rt", type=int, default=None, metavar="PRIO",
                    help="run the host loop and the servers under SCHED_FIFO PRIO, as a real-time bench would "
                         "(needs root or CAP_SYS_NICE)")
    ap.add_argument("--pin", action="store_true", help="pin the host to CPU 0 and the servers to CPU 1")
    ap.add_argument("--gc-off", action="store_true", help="freeze the heap and disable gc in host and servers")
    ap.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                    help="servers poll without sleeping for the last US µs before each real-time tick")
    ap.add_argument("--host-spin-us", type=float, default=0.0, metavar="US",
                    help="host transport polls without sleeping for up to US µs before each read (URL spin_us)")
    ap.add_argument("--best", action="store_true",
                    help="the documented real-time settings: --rt 10 --pin --gc-off --spin-us 300")
    args = ap.parse_args(argv)
    if args.best:
        args.rt = 10 if args.rt is None else args.rt
        args.pin, args.gc_off = True, True
        args.spin_us = args.spin_us or 300.0
    seconds = 1.0 if args.quick else args.seconds
    print(f"bench_bridge on {platform.node()} ({os.cpu_count()} cores, Python {platform.python_version()}), "
          f"load average {os.getloadavg()[0]:.2f}: figures are noisy when the machine is shared")
    from piezo_hil.hal.rt import apply_realtime

    RUN.rt_priority, RUN.pin, RUN.gc_off, RUN.spin_us = args.rt, args.pin, args.gc_off, args.spin_us
    RUN.host_spin_us = args.host_spin_us
    host = apply_realtime(cpu=0 if args.pin else None, fifo_priority=args.rt, gc_off=args.gc_off,
                          timer_slack_ns=1)
    print(f"host: {host.describe()}" + (f", transport spin_us={RUN.host_spin_us:g}" if RUN.host_spin_us else "")
          + f"; servers: {' '.join(RUN.server_args()) or 'default options'}"
          + (f", SCHED_FIFO {args.rt}" if args.rt is not None else ""))
    search_s = 2.0 if args.quick else args.search_seconds
    bench_timer(2.0 if args.quick else 5.0)
    if args.timer_only:
        return 0
    want_lock = not args.realtime_only
    want_rt = not (args.lockstep_only or args.raw_only)
    raw = bench_raw(seconds) if want_lock else {}
    if want_rt and not args.no_search:
        bench_raw_paced(search_s, ("pty", "socket"))
    if args.raw_only:
        return 0
    if _bridge_available() is None:
        print("\nSERVO: the Bridge (piezo_hil.hal.open_bridge) is not available in this tree; raw baseline only")
        return 0
    servo = bench_servo_lockstep(seconds, raw, max(1, args.rounds)) if want_lock else {}
    if want_rt:
        bench_servo_realtime(seconds, args.rt_rate)
    # in-process first: the same firmware and host loop with no link between them, the floor this
    # machine's scheduling sets for any link
    best = bench_servo_search(search_s, ("in-process", "pty", "socket")) if want_rt and not args.no_search else {}
    print("\nAGAINST THE GOALS (issue 3)")
    if "in-process" in OVERHEAD_US:
        overhead_us = OVERHEAD_US["in-process"]
        print(f"  in-process protocol+HAL overhead per tick <= 10 µs: about {overhead_us:.1f} µs (median tick minus "
              f"median twin.step; scripts/bench_protocol.py measures it more carefully)")
    for name in ("pty", "socket"):
        if name in servo:
            rfig, sfig = servo[name]
            ratio = sfig.rate_hz / rfig.rate_hz
            print(f"  {name:6s} lockstep servo >= 50 % of raw: {100 * ratio:.0f} % "
                  f"({sfig.rate_hz:.0f}/s vs raw {rfig.rate_hz:.0f}/s; {'met' if ratio >= 0.5 else 'NOT met'})")
    if "in-process" in best:
        print(f"  (no link, in one process: {_rate_text(best.pop('in-process'), SERVO_LADDER_HZ)} with < 0.1 % misses "
              "for the same firmware and host loop: what the machine allows before any link)")
    for name, rate in best.items():
        print(f"  {name:6s} real-time >= 2 kHz for {search_s:g} s with < 0.1 % misses: {_rate_text(rate, SERVO_LADDER_HZ)} "
              f"({'met' if rate >= 2000 else 'NOT met'})")
    print(f"  load average at the end: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
