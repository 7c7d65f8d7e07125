"""The contract every bridge backend keeps: one suite, parametrised over backends.

In-process backends always run; served backends (pty, socket, emulated USB) join when their
transports are present. Streaming and servo results must be bit-identical to ``twin://``
with the same seed: the firmware takes the same physics path whatever carries the bytes.
"""

from __future__ import annotations

import time
import contextlib
from typing import Callable, Iterator

import numpy as np
import pytest

from firmware_sim.testing import serve_pty, serve_tcp
from piezo_hil.errors import BridgeConnectionError, BridgeTimeoutError, FaultError, LifecycleError
from piezo_hil.hal import Bridge, BridgeConfig, open_bridge
from piezo_hil.protocol.messages import Fault, SampleFlag

SEED = 1
CFG = BridgeConfig(sample_rate_hz=20_000, u_min_v=-2.0, u_max_v=10.0, watchdog_s=2.0, safe_v=0.0,
                   safe_ramp_s=0.01, max_deadline_misses=10)

Opener = Callable[[], Bridge]


def _in_process(url: str) -> Opener:
    return lambda: open_bridge(url)


class _Served:
    """Server processes for one test module: shared ones, and fresh ones on demand."""

    def __init__(self) -> None:
        self._stack = contextlib.ExitStack()

    def start(self, kind: str, realtime: bool = False) -> Opener:
        if kind == "usb":
            # the emulated pyusb backend: pyusb drives it as it drives libusb
            from firmware_sim.firmware import make_device
            from firmware_sim.usb import EmulatedUsbBackend
            backend = EmulatedUsbBackend(make_device(seed=SEED, realtime=realtime))
            op = lambda: open_bridge("usb://1209:0001?timeout=5", backend=backend)  # noqa: E731
            op.kill = backend.unplug  # type: ignore[attr-defined]
            op.device = backend.device  # type: ignore[attr-defined]
            return op
        serve = serve_pty if kind == "pty" else serve_tcp
        srv = self._stack.enter_context(serve(twin="p753_e501", seed=SEED, realtime=realtime))
        op = lambda: open_bridge(srv.url + "?timeout=5")  # noqa: E731
        op.kill = srv.kill  # type: ignore[attr-defined]
        return op

    def close(self) -> None:
        self._stack.close()


KINDS = ["twin", "twin+framed", "pty", "socket", "usb"]


def _open(kind: str, servers: _Served) -> Opener:
    if kind in ("twin", "twin+framed"):
        return _in_process(f"{kind}://?seed={SEED}")
    return servers.start(kind)


@pytest.fixture(scope="module")
def _module_servers() -> Iterator[_Served]:
    s = _Served()
    yield s
    s.close()


@pytest.fixture(scope="module", params=KINDS)
def opener(request: pytest.FixtureRequest, _module_servers: _Served) -> Opener:
    """One device per backend, shared by the tests of this module (its twin has a history)."""
    return _open(request.param, _module_servers)


@pytest.fixture(params=KINDS)
def fresh_opener(request: pytest.FixtureRequest) -> Iterator[Opener]:
    """A new device (new server process) for one test: its twin starts like a fresh twin://."""
    s = _Served()
    yield _open(request.param, s)
    s.close()


def _wave(n: int = 2300) -> np.ndarray:
    t = np.arange(n) / CFG.sample_rate_hz
    u = 4.0 + 5.0 * np.sin(2 * np.pi * 40.0 * t)        # peaks at 9 V
    u[1500:1510] = 11.5                                  # beyond u_max: must be clamped
    return u


def _servo_run(b: Bridge, n: int = 300) -> list[tuple[int, float, float, int]]:
    s = b.servo_begin()
    out = [(s.tick, s.y_um, s.u_applied_v, s.flags)]
    u = 0.0
    for k in range(n):
        u = 2.0 + 0.02 * k - 0.1 * (s.y_um - 1.0)         # a plant-dependent answer
        s = b.servo_step(u)
        out.append((s.tick, s.y_um, s.u_applied_v, s.flags))
    b.servo_end()
    return out


def test_contract_handshake(opener: Opener) -> None:
    with opener() as b:
        i = b.info
        assert i.protocol_version == "1.0"
        assert (i.dac_bits, i.adc_bits) == (16, 16)
        assert i.u_range_v[0] <= -2.0 and i.u_range_v[1] >= 12.0
        assert i.y_range_um[0] < 0 < 11.9 < i.y_range_um[1]
        assert i.max_rate_hz >= 50_000 and i.has_truth
        assert i.model.startswith("twin-p753")
        assert b.phase == "open"


def test_contract_stream_and_servo_bit_identical_to_in_process(fresh_opener: Opener) -> None:
    u = _wave()
    with open_bridge(f"twin://?seed={SEED}") as ref:
        ref.configure(CFG)
        ref.arm()
        want = ref.stream(u)
        want_servo = _servo_run(ref)
    with fresh_opener() as b:
        b.configure(CFG)
        b.arm()
        r = b.stream(u)
        got_servo = _servo_run(b)
        b.disarm()
    assert len(r.y_um) == len(u)
    assert np.array_equal(r.adc_codes, want.adc_codes)
    assert np.array_equal(r.flags, want.flags)
    assert np.array_equal(r.y_um, want.y_um)
    assert r.true_um is not None and abs(r.true_um[-1] - r.y_um[-1]) < 0.2
    assert got_servo == want_servo
    ticks = [g[0] for g in got_servo]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))


def test_contract_servo_mode(opener: Opener) -> None:
    with opener() as b:
        b.configure(CFG)
        b.arm()
        s0 = b.servo_begin()
        ys = []
        s = s0
        for k in range(400):
            s = b.servo_step(5.0)
            ys.append(s.y_um)
            assert s.tick == s0.tick + k + 1
        assert s.u_applied_v == pytest.approx(5.0, abs=b.info.u_lsb_v)
        assert b.true_position_um is not None
        b.servo_end()
        b.disarm()
    assert ys[-1] > ys[0] + 1.0                       # the stage moved toward the 5 V position


def test_contract_limits_clamp_and_report(opener: Opener) -> None:
    u = _wave()
    with opener() as b:
        b.configure(CFG)
        before = b.status().clamped
        b.arm()
        r = b.stream(u)
        over = u > CFG.u_max_v
        assert np.all(r.flags[over] & SampleFlag.CLAMPED)
        assert not np.any(r.flags[~over] & SampleFlag.CLAMPED)
        b.servo_begin()
        s = b.servo_step(12.5)
        assert s.flags & SampleFlag.CLAMPED and s.u_applied_v <= CFG.u_max_v
        s = b.servo_step(-2.9)
        assert s.flags & SampleFlag.CLAMPED and s.u_applied_v >= CFG.u_min_v
        b.servo_end()
        st = b.status()
        assert st.clamped - before == int(over.sum()) + 2 and st.fault == Fault.NONE
        b.disarm()


def test_contract_watchdog_fault_and_recovery(opener: Opener) -> None:
    with opener() as b:
        b.configure(BridgeConfig(sample_rate_hz=20_000, watchdog_s=0.05, safe_ramp_s=0.005))
        b.arm()
        time.sleep(0.2)                       # the host goes quiet while armed
        with pytest.raises(FaultError, match="watchdog") as ei:
            b.stream(np.full(100, 1.0))
        assert ei.value.name == "WATCHDOG"
        st = b.status()
        assert st.fault == Fault.WATCHDOG and st.dac_code == b.u_to_code(0.0)
        b.clear_fault()
        b.configure(CFG)
        b.arm()
        assert len(b.stream(np.full(100, 1.0)).y_um) == 100


def test_contract_lifecycle_order(opener: Opener) -> None:
    with opener() as b:
        with pytest.raises(LifecycleError, match="configuration"):
            b.arm()
        with pytest.raises(LifecycleError):
            b.stream(np.zeros(10))
        b.configure(CFG)
        with pytest.raises(LifecycleError):
            b.servo_begin()
        b.arm()
        with pytest.raises(LifecycleError):
            b.configure(CFG)
        with pytest.raises(LifecycleError):
            b.servo_step(0.0)
        b.servo_begin()
        with pytest.raises(LifecycleError):
            b.stream(np.zeros(10))
        b.servo_end()
        b.disarm()
        b.close()
        with pytest.raises(LifecycleError):
            b.configure(CFG)


def test_contract_close_and_reopen(opener: Opener) -> None:
    b = opener()
    b.configure(CFG)
    b.arm()
    b.stream(np.full(50, 0.5))
    b.close()
    b.close()                                 # idempotent
    assert b.phase == "closed" and b.true_position_um is None
    with opener() as b2:
        assert b2.info.protocol_version == "1.0"
        b2.configure(CFG)
        b2.arm()
        r = b2.stream(np.full(50, 0.5))
        assert len(r.y_um) == 50
        b2.disarm()


@pytest.mark.parametrize("kind", ["pty", "socket", "usb"])
def test_contract_realtime_device_then_link_loss(kind: str) -> None:
    """A wall-clock paced device in another process: servo ticks advance, streams play out
    whole; then the device dies mid-run and the host says what happened."""
    s = _Served()
    try:
        op = s.start(kind, realtime=True)
        b = op()
        assert b.info.realtime
        b.configure(BridgeConfig(sample_rate_hz=2000, max_deadline_misses=65535, watchdog_s=2.0))
        b.arm()
        s0 = b.servo_begin()
        ticks = [s0.tick]
        for _ in range(150):
            ticks.append(b.servo_step(2.0).tick)
        b.servo_end()
        assert all(b2 > a for a, b2 in zip(ticks, ticks[1:]))       # always a newer sample
        st = b.status()
        assert st.fault == Fault.NONE and st.deadline_misses <= ticks[-1] - ticks[0]
        r = b.stream(np.linspace(0.0, 3.0, 1200))                    # three blocks of at most 512
        assert len(r.y_um) == 1200 and r.first_tick > ticks[-1]
        assert b.status().state == 2                                 # ARMED again after the LAST block
        b.servo_begin()
        for _ in range(20):
            b.servo_step(3.0)
        op.kill()                                  # the device process dies / the cable is pulled
        with pytest.raises((BridgeConnectionError, BridgeTimeoutError)) as ei:
            for _ in range(3):
                b.servo_step(3.0)
        msg = str(ei.value)
        assert "servo_step" in msg and "watchdog" in msg and "safe" in msg
        if kind == "usb":                          # the board is still here to look at
            dev = op.device
            assert (dev.core.state, dev.core.fault) == (5, Fault.LINK_LOST)
            dev.poll(time.monotonic() + 0.05)      # ramp time passes (safe_ramp_s = 0.05 s)
            assert dev.core.code == b.u_to_code(0.0)
        b.close()                                  # closing a dead link is quiet
    finally:
        s.close()
