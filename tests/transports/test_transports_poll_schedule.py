"""The emulated bridge's poll schedule: ``poll_interval_s`` counts from the ``now_s`` of the latest
call, as every server adds it to that ``now_s`` (serve.py, usb.py, direct.py). Counting from the
clock read afterwards scheduled each next poll early by the call's own duration."""

from __future__ import annotations

import pytest

from firmware_sim.firmware import make_device
from piezo_hil.protocol.framing import PROTOCOL_VERSION
from piezo_hil.protocol.messages import SLEW_UNLIMITED, WireConfig

RATE_HZ = 2000


def _servoing_device(t0_s: float):
    dev = make_device(seed=1, realtime=True)
    core = dev.core
    core.hello(PROTOCOL_VERSION, t0_s)
    core.configure(WireConfig(RATE_HZ, 0, 65535, SLEW_UNLIMITED, 2_000_000, 1 << 14, 1000, 100, 0), t0_s)
    dev.poll(t0_s + 0.01)                       # the configure ramp has played
    core.arm(t0_s + 0.01)
    core.servo_begin(t0_s + 0.01)
    return dev


@pytest.mark.parametrize("t0_s", [10.0, 1e6])   # far from the wall clock either way
def test_servo_tick_is_due_one_period_after_the_now_of_the_latest_call(t0_s: float) -> None:
    dev = _servoing_device(t0_s)
    core = dev.core
    dt = 1.0 / RATE_HZ
    t1 = t0_s + 0.01
    assert dev.poll(t1) == b""                     # no tick due yet
    assert dev.poll_interval_s() == pytest.approx(dt, abs=1e-9)
    dev.poll(t1 + 0.25 * dt)
    assert dev.poll_interval_s() == pytest.approx(0.75 * dt, abs=1e-9)
    tick = core.tick
    assert dev.poll(t1 + dt) != b""                # the tick runs when the interval says
    assert core.tick == tick + 1
    assert dev.poll_interval_s() == pytest.approx(dt, abs=1e-9)
