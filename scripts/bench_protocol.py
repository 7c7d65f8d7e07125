#!/usr/bin/env python3
"""Protocol + HAL overhead in process, per servo tick, beside the twin's own physics step.

    PYTHONPATH=. python scripts/bench_protocol.py [--ticks 20000]

Prints, measured in the same process one after the other:

* twin.step alone (the physics every backend pays);
* servo_step through twin:// (firmware state machine, no framing) and through twin+framed://
  (COBS/CRC framing both ways, the firmware's byte layer, the host decoder);
* the overhead = backend − twin.step, per tick (goal: ≤ 10 µs for twin://);
* the codec alone: encode + decode of one SERVO_OUT and one SAMPLE frame, through the general
  framing and through the servo fast path (``piezo_hil.protocol.fast``) the HAL and firmware use;
* open-loop stream throughput (samples/s) for both;
* the firmware's tick behind its byte layer, warm and after the caches were evicted (as when the
  device process waits between ticks on a shared machine).

Nothing is asserted; on a shared machine the figures move from run to run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from firmware_sim.firmware.wrap import TwinAdapter  # noqa: E402
from firmware_sim.twin import load_twin_params  # noqa: E402
from piezo_hil.hal import BridgeConfig, open_bridge  # noqa: E402
from piezo_hil.protocol import messages as m  # noqa: E402
from piezo_hil.protocol.framing import FrameDecoder, encode_frame  # noqa: E402
from piezo_hil.protocol.messages import Msg  # noqa: E402

RATE = 50_000


def per_tick_us(fn, n: int, repeats: int = 5) -> float:
    """Best-of-``repeats`` mean µs per call of ``fn(n)``, in this thread's CPU time.

    CPU time (not wall time) leaves out the time the thread was preempted, which on a shared
    machine dominates wall-clock figures; everything measured here runs in this one thread.
    """
    runs = []
    for _ in range(repeats):
        t0 = time.thread_time()
        fn(n)
        runs.append((time.thread_time() - t0) / n * 1e6)
    return min(runs)


def twin_alone(n: int, truth: bool) -> float:
    tw = TwinAdapter(load_twin_params("p753_e501"), RATE, 0)
    code = 12288 + 8192

    def run(k: int) -> None:
        step = tw.step
        for _ in range(k):
            step(code)
            if truth:
                tw.true_position_um
    return per_tick_us(run, n)


def servo(url: str, n: int, truth: bool) -> float:
    b = open_bridge(url)
    b.configure(BridgeConfig(sample_rate_hz=RATE, report_truth=truth, watchdog_s=10.0))
    b.arm()
    b.servo_begin()

    def run(k: int) -> None:
        step = b.servo_step
        for _ in range(k):
            step(2.0)
    us = per_tick_us(run, n)
    b.servo_end()
    b.close()
    return us


def stream_rate(url: str, n: int) -> float:
    b = open_bridge(url)
    b.configure(BridgeConfig(sample_rate_hz=RATE, watchdog_s=10.0))
    b.arm()
    u = 3.0 + 2.0 * np.sin(np.linspace(0, 20 * np.pi, n))
    t0 = time.thread_time()
    b.stream(u)
    dt = time.thread_time() - t0
    b.close()
    return n / dt


class NullTwin:
    """A plant that costs nothing: isolates the protocol + HAL cost per tick."""

    true_position_um = 1.0

    def step(self, code: int) -> tuple[int, bool]:
        return 33000, False

    def run_block(self, codes: np.ndarray) -> object:
        n = len(codes)
        return type("B", (), {"adc_codes": np.full(n, 33000), "saturated": np.zeros(n, bool),
                              "true_um": np.ones(n)})()


def null_servo(framed: bool, n: int, truth: bool) -> float:
    from firmware_sim.firmware import BridgeFirmware, FramedDevice, board_for_twin
    from piezo_hil.hal.base import Bridge
    from piezo_hil.hal.framed import FramedLink
    from piezo_hil.hal.loop import LoopTransport
    from piezo_hil.hal.twin import DirectLink
    dev = FramedDevice(BridgeFirmware(board_for_twin(load_twin_params("p753_e501"), 0), lambda r: NullTwin()))
    b = Bridge(FramedLink(LoopTransport(dev)) if framed else DirectLink(dev), "null")
    b.configure(BridgeConfig(sample_rate_hz=RATE, report_truth=truth, watchdog_s=10.0))
    b.arm()
    b.servo_begin()

    def run(k: int) -> None:
        step = b.servo_step
        for _ in range(k):
            step(2.0)
    us = per_tick_us(run, n)
    b.close()
    return us


def codec_us(n: int) -> float:
    dec = FrameDecoder()
    pack_out, pack_s = m.SERVO_OUT.pack, m.SAMPLE.pack

    def run(k: int) -> None:
        for i in range(k):
            f1 = encode_frame(Msg.SERVO_OUT, i & 0xFF, pack_out(i, 20000))
            dec.feed(f1)
            f2 = encode_frame(Msg.SAMPLE, i & 0xFF, pack_s(i + 1, 33000, 20000, 0))
            dec.feed(f2)
    return per_tick_us(run, n)


def fast_codec_us(n: int) -> float:
    """The same two frames through the servo hot path (piezo_hil.protocol.fast), as host and firmware use it."""
    from piezo_hil.protocol import fast

    enc_out, dec_out, enc_s = fast.encode_servo_out, fast.decode_servo_out, fast.encode_sample
    unpack_s, residue, crc = fast.SAMPLE_PACKET.unpack, fast.CRC_RESIDUE, __import__("zlib").crc32
    raw = fast.cobs_decode_raw

    def run(k: int) -> None:
        for i in range(k):
            dec_out(enc_out(i & 0xFF, i, 20000))
            f2 = enc_s(i & 0xFF, i + 1, 33000, 20000, 0)
            pkt = raw(f2[:-1])
            if pkt is not None and crc(pkt) == residue:
                unpack_s(pkt)
    return per_tick_us(run, n)


def device_tick_cold_us(n: int) -> tuple[float, float]:
    """The firmware's per-tick cost behind its byte layer (twin included), warm and from cold caches.

    Warm: SERVO_OUT frames back to back. Cold: an 8 MB write sweep between ticks evicts the
    caches first, as happens when the device process waits between ticks on a shared machine;
    the sweep's own cost is measured alone and subtracted.
    """
    from firmware_sim.firmware import make_device
    from piezo_hil.protocol import fast

    dev = make_device(seed=1)
    cfg = m.WireConfig(RATE, 1000, 60000, m.SLEW_UNLIMITED, 2_000_000, 20000, 1000, 10, 0)
    for fr in (encode_frame(Msg.HELLO, 0, m.HELLO.pack(0x0100)), encode_frame(Msg.CONFIGURE, 1, m.encode_config(cfg)),
               encode_frame(Msg.ARM, 2)):
        dev.receive(fr, time.monotonic())
    reply = dev.receive(encode_frame(Msg.SERVO_BEGIN, 3), time.monotonic())
    tick = [m.SAMPLE.unpack(FrameDecoder().feed(reply)[0].payload)[0]]
    junk = bytearray(8 << 20)
    ones = b"\x01" * len(range(0, len(junk), 64))

    def run(k: int, sweep: bool, device: bool) -> None:
        rcv, enc, mono = dev.receive, fast.encode_servo_out, time.monotonic
        for i in range(k):
            if sweep:
                junk[::64] = ones
            if device:
                rcv(enc(i & 0xFF, tick[0], 20000 + (i & 0xFF)), mono())
                tick[0] += 1

    warm = per_tick_us(lambda k: run(k, False, True), n)
    k = max(200, n // 10)
    cold = per_tick_us(lambda j: run(j, True, True), k, 3) - per_tick_us(lambda j: run(j, True, False), k, 3)
    return warm, cold


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20_000)
    a = ap.parse_args()
    n = a.ticks
    print(f"per servo tick, best of 5 runs of {n} ticks at {RATE} Hz (lockstep), µs of CPU time; "
          f"load average {os.getloadavg()[0]:.1f}")
    for truth in (False, True):
        base = twin_alone(n, truth)
        d = servo("twin://", n, truth)
        f = servo("twin+framed://", n, truth)
        label = "with true position" if truth else "sensor only"
        print(f"  [{label}]")
        print(f"    twin.step alone           {base:7.2f}")
        print(f"    twin://        servo_step {d:7.2f}   overhead {d - base:6.2f}")
        print(f"    twin+framed:// servo_step {f:7.2f}   overhead {f - base:6.2f}")
    for truth in (False, True):
        d = null_servo(False, n, truth)
        f = null_servo(True, n, truth)
        print(f"  with a no-cost plant ({'with' if truth else 'without'} true position): protocol + HAL per tick: "
              f"twin:// {d:.2f} µs, twin+framed:// {f:.2f} µs")
    warm, cold = device_tick_cold_us(n)
    print(f"  firmware tick behind its byte layer (SERVO_OUT in, SAMPLE out, twin included): warm {warm:.2f} µs, "
          f"after an 8 MB cache sweep {cold:.2f} µs")
    print(f"  codec alone (encode+decode SERVO_OUT and SAMPLE): general framing {codec_us(n):.2f} µs, "
          f"servo fast path {fast_codec_us(n):.2f} µs")
    for url in ("twin://", "twin+framed://"):
        rates = [stream_rate(url, 100_000) for _ in range(3)]
        print(f"  stream {url:15s} {statistics.median(rates) / 1e3:8.1f} k samples/s (100k samples, CPU time, median of 3)")


if __name__ == "__main__":
    main()
