"""The echo devices behind the raw baselines, driven with explicit times (no clock, no timing)."""

from __future__ import annotations

import math
import struct

import pytest

from firmware_sim.echo import EchoDevice, PacedEchoDevice

S = struct.Struct("<IIQ")


def test_echo_device_echoes_and_ticks_on_schedule() -> None:
    dev = EchoDevice()
    assert dev.receive(b"abc", 0.0) == b"abc"
    assert dev.poll(100.0) == b""
    assert math.isinf(dev.poll_interval_s())
    tick = EchoDevice(tick_s=0.01)
    assert tick.poll(1.0) == b""  # the first poll starts the clock
    assert tick.poll_interval_s() == pytest.approx(0.01)
    assert tick.poll(1.005) == b""
    assert tick.poll(1.0351) == b"..."  # ticks at 1.01, 1.02, 1.03
    assert tick.poll_interval_s() == pytest.approx(0.0049)
    tick.link_lost(2.0)
    assert tick.links_lost == 1 and tick.poll(2.5) == b""


def test_paced_echo_counts_late_and_skipped_answers() -> None:
    dev = PacedEchoDevice(rate_hz=1000.0)
    assert math.isinf(dev.poll_interval_s())  # idle until the host starts it
    first = dev.receive(S.pack(0, 0, 0), 10.0)
    seq, misses, _ = S.unpack(first)
    assert (seq, misses) == (1, 0)
    # answered in time: no miss at the next tick
    assert dev.receive(S.pack(1, 0, 0), 10.0002) == b""
    seq, misses, _ = S.unpack(dev.poll(10.001))
    assert (seq, misses) == (2, 0)
    # not answered before the next tick: one miss
    seq, misses, _ = S.unpack(dev.poll(10.002))
    assert (seq, misses) == (3, 1)
    # a wrong sequence number is no answer
    dev.receive(S.pack(2, 0, 0), 10.0025)
    seq, misses, _ = S.unpack(dev.poll(10.003))
    assert (seq, misses) == (4, 2)
    # answered, then the device itself is polled 3.5 periods late: the 3 skipped ticks are misses
    dev.receive(S.pack(4, 0, 0), 10.0031)
    seq, misses, _ = S.unpack(dev.poll(10.0075))
    assert (seq, misses) == (8, 5)
    assert dev.ticks == 8
    dev.link_lost(11.0)
    assert (dev.seq, dev.misses) == (0, 0) and math.isinf(dev.poll_interval_s())
