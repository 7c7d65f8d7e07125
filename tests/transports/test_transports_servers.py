"""The servers' side of the ByteDevice contract, watched from inside (server in a thread).

The separate-process tests show the bytes arrive; these show *which device calls* a server
makes: receive on input, poll within poll_interval_s, link_lost on hang-up, and nothing while
a lockstep device is idle.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import pytest

from firmware_sim.echo import EchoDevice
from firmware_sim.serve import ByteDevice, serve_pty, serve_tcp
from firmware_sim.testing import read_exactly, serve_in_thread
from piezo_hil.hal.transports.direct import DirectTransport
from piezo_hil.hal.transports.serial import open_serial


class RecordingDevice:
    """Echoes input and records every call the server makes."""

    def __init__(self, interval_s: float = math.inf) -> None:
        self.interval_s = interval_s
        self.calls: list[tuple[str, float]] = []
        self.lock = threading.Lock()

    def receive(self, data: bytes, now_s: float) -> bytes:
        with self.lock:
            self.calls.append(("receive", now_s))
        return data

    def poll(self, now_s: float) -> bytes:
        with self.lock:
            self.calls.append(("poll", now_s))
        return b""

    def poll_interval_s(self) -> float:
        return self.interval_s

    def link_lost(self, now_s: float) -> None:
        with self.lock:
            self.calls.append(("link_lost", now_s))

    def kinds(self) -> list[str]:
        with self.lock:
            return [k for k, _ in self.calls]


def _wait_for(pred: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


@pytest.mark.parametrize("serve", [serve_pty, serve_tcp], ids=["pty", "tcp"])
def test_lockstep_device_gets_receive_and_link_lost_but_no_polls(serve) -> None:
    dev = RecordingDevice()
    with serve_in_thread(serve, dev) as url:
        t = open_serial(url)
        t.write(b"abc")
        assert read_exactly(t, 3) == b"abc"
        time.sleep(0.1)  # idle: an inf poll interval must not be polled
        t.close()
        assert _wait_for(lambda: "link_lost" in dev.kinds())
    kinds = dev.kinds()
    assert "poll" not in kinds
    assert kinds.count("link_lost") == 1
    assert kinds[0] == "receive"
    stamps = [s for _, s in dev.calls]
    assert stamps == sorted(stamps)  # now_s is monotonic


@pytest.mark.parametrize("serve", [serve_pty, serve_tcp], ids=["pty", "tcp"])
def test_real_time_device_is_polled_about_every_interval(serve) -> None:
    dev = RecordingDevice(interval_s=0.005)
    with serve_in_thread(serve, dev) as url:
        t = open_serial(url)
        t.write(b"x")
        assert read_exactly(t, 1) == b"x"
        time.sleep(0.2)
        t.close()
    polls = [s for k, s in dev.calls if k == "poll"]
    # 0.2 s at 5 ms is 40 polls; a loaded machine gives fewer, never a busy loop's thousands
    assert 5 <= len(polls) <= 200
    gaps = [b - a for a, b in zip(polls, polls[1:])]
    assert min(gaps) >= 0.004  # not polled early


def test_direct_transport_keeps_the_contract() -> None:
    t = DirectTransport(EchoDevice())
    t.write(b"hi")
    assert t.read(0.0) == b"hi"
    assert t.read(0.01) == b""  # lockstep echo: nothing later
    t.close()
    assert t.device.links_lost == 1
    ticking = DirectTransport(EchoDevice(tick_s=0.002))
    got = read_exactly(ticking, 3, timeout_s=5.0)
    assert len(got) >= 3 and set(got) == {ord(".")}  # a late poll delivers every tick it passed
    ticking.close()
