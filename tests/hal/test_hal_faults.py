"""Safety and faults, in process: limits enforced in the firmware, link loss, host stalls,
FIFO underrun, out-of-lifecycle commands, bad configuration."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pytest

from firmware_sim.firmware import make_device
from piezo_hil.errors import (
    BridgeTimeoutError,
    ConfigError,
    DataError,
    FaultError,
    LifecycleError,
)
from piezo_hil.hal import Bridge, BridgeConfig, open_bridge
from piezo_hil.hal.framed import FramedLink
from piezo_hil.hal.loop import LoopTransport
from piezo_hil.protocol import messages as m
from piezo_hil.protocol.framing import FrameDecoder, encode_frame
from piezo_hil.protocol.messages import Err, Fault, Msg, SampleFlag, State

RATE = 20_000


class SpyTwin:
    """Records every DAC code the firmware hands the plant."""

    def __init__(self, twin: Any) -> None:
        self.twin = twin
        self.codes: list[int] = []

    def step(self, code: int) -> tuple[int, bool]:
        self.codes.append(code)
        return self.twin.step(code)

    def run_block(self, codes: np.ndarray) -> Any:
        self.codes.extend(int(c) for c in codes)
        return self.twin.run_block(codes)

    @property
    def true_position_um(self) -> float:
        return self.twin.true_position_um


class FakeClock:
    """Device-side wall clock for real-time tests: moves ``auto_s`` per reading, or on demand."""

    def __init__(self, auto_s: float = 0.0) -> None:
        self.t = 1000.0
        self.auto_s = auto_s

    def __call__(self) -> float:
        self.t += self.auto_s
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def framed(realtime: bool = False, clock: Any = time.monotonic, timeout_s: float = 0.5,
           **board: Any) -> tuple[Bridge, Any, LoopTransport]:
    dev = make_device(seed=2, realtime=realtime, **board)
    tr = LoopTransport(dev, clock)
    return Bridge(FramedLink(tr, timeout_s=timeout_s), "twin+framed://"), dev, tr


def spy(core: Any) -> SpyTwin:
    s = SpyTwin(core.twin)
    core.twin = s
    return s


@pytest.fixture(params=["twin", "twin+framed"])
def bridge_and_core(request: pytest.FixtureRequest) -> Any:
    if request.param == "twin":
        b = open_bridge("twin://?seed=2")
        yield b, b._link.core
    else:
        b, dev, _ = framed()
        yield b, dev.core
    b.close()


# ------------------------------------------------------------------- limits
def test_output_beyond_limits_is_clamped_reported_never_applied(bridge_and_core: Any) -> None:
    b, core = bridge_and_core
    b.configure(BridgeConfig(sample_rate_hz=RATE, u_min_v=-1.0, u_max_v=8.0))
    w = b._wire
    tw = spy(core)
    b.arm()
    u = np.concatenate([np.linspace(0, 12.9, 500), np.linspace(12.9, -2.9, 700)])
    r = b.stream(u)
    b.servo_begin()
    hi = b.servo_step(12.0)
    lo = b.servo_step(-2.5)
    b.servo_end()
    assert min(tw.codes) >= w.u_min_code and max(tw.codes) <= w.u_max_code
    assert max(tw.codes) == w.u_max_code and min(tw.codes) == w.u_min_code
    out = (u > 8.0 + 1e-3) | (u < -1.0 - 1e-3)
    assert np.array_equal((r.flags & SampleFlag.CLAMPED) != 0, out)
    assert hi.flags & SampleFlag.CLAMPED and math.isclose(hi.u_applied_v, b.code_to_u(w.u_max_code))
    assert lo.flags & SampleFlag.CLAMPED and math.isclose(lo.u_applied_v, b.code_to_u(w.u_min_code))
    assert b.status().clamped == int(out.sum()) + 2


def test_slew_limit_is_enforced_in_firmware(bridge_and_core: Any) -> None:
    b, core = bridge_and_core
    b.configure(BridgeConfig(sample_rate_hz=RATE, slew_v_per_s=100.0))
    per_tick = b._wire.slew_q16 / 65536
    tw = spy(core)
    b.arm()
    u = np.concatenate([np.zeros(10), np.full(1500, 5.0)])   # a 5 V step: 50 ms at 100 V/s
    r = b.stream(u)
    steps = np.abs(np.diff(np.asarray(tw.codes)))
    assert steps.max() <= math.ceil(per_tick)
    n_limited = r.count(SampleFlag.SLEW_LIMITED)
    assert abs(n_limited - 5.0 / 100.0 * RATE) <= 2
    assert tw.codes[-1] == b.u_to_code(5.0)


# ------------------------------------------------------------------- link loss
def test_link_loss_mid_run_watchdog_ramps_to_safe_and_host_says_so() -> None:
    b, dev, tr = framed(timeout_s=0.1)
    core = dev.core
    b.configure(BridgeConfig(sample_rate_hz=RATE, watchdog_s=0.05, safe_v=0.5, safe_ramp_s=0.01))
    tw = spy(core)
    b.arm()
    s = b.servo_begin()
    for _ in range(200):
        s = b.servo_step(6.0)
    n_before = len(tw.codes)
    tr.cut()                                          # cable pulled
    with pytest.raises(BridgeTimeoutError) as ei:
        b.servo_step(6.0)
    msg = str(ei.value)
    assert "servo_step" in msg and "watchdog (0.05 s)" in msg and "safe 0.500 V" in msg
    dev.poll(time.monotonic())                        # the device's own clock runs on
    assert (core.state, core.fault) == (State.FAULT, Fault.WATCHDOG)
    safe = b.u_to_code(0.5)
    ramp = tw.codes[n_before:]
    assert ramp[-1] == safe == core.code
    assert len(ramp) <= math.ceil(0.01 * RATE)        # within safe_ramp_s
    assert all(a >= c for a, c in zip(ramp, ramp[1:]))  # monotone, from 6 V down to 0.5 V
    # reconnecting: the handshake works, the fault is reported, commands are refused
    b2 = Bridge(FramedLink(LoopTransport(dev), timeout_s=0.5), "twin+framed://")
    assert b2.status().fault == Fault.WATCHDOG
    with pytest.raises(FaultError, match="watchdog"):
        b2.configure(BridgeConfig(sample_rate_hz=RATE))
    b2.clear_fault()
    b2.configure(BridgeConfig(sample_rate_hz=RATE))
    b2.arm()
    b2.close()


def test_transport_reports_link_lost_device_goes_safe() -> None:
    b, dev, tr = framed()
    b.configure(BridgeConfig(sample_rate_hz=RATE, safe_v=0.0, safe_ramp_s=0.002))
    b.arm()
    b.stream(np.full(300, 7.0))
    tr.close()                                       # e.g. USB reset: the server calls link_lost
    assert (dev.core.state, dev.core.fault) == (State.FAULT, Fault.LINK_LOST)
    assert dev.core.code == b.u_to_code(0.0)


# ------------------------------------------------------------------- real time
def test_host_stall_in_servo_mode_counts_misses_then_faults() -> None:
    clock = FakeClock(auto_s=1e-5)
    b, dev, _ = framed(realtime=True, clock=clock)
    assert b.info.realtime
    b.configure(BridgeConfig(sample_rate_hz=1000, max_deadline_misses=5, watchdog_s=5.0,
                             safe_v=0.0, safe_ramp_s=0.01))
    b.arm()
    s = b.servo_begin()
    for _ in range(50):
        s = b.servo_step(3.0)
        assert not s.flags & SampleFlag.MISSED
    assert b.status().deadline_misses == 0
    clock.advance(0.0025)                           # late by two periods: held, counted, no fault
    s = b.servo_step(3.0)
    st = b.status()
    assert 1 <= st.deadline_misses <= 3 and st.fault == Fault.NONE and st.late_outputs == 1
    assert s.flags & SampleFlag.MISSED
    for _ in range(20):
        s = b.servo_step(3.0)
    clock.advance(0.1)                              # the host stalls for 100 periods
    with pytest.raises(FaultError, match="deadline") as ei:
        b.servo_step(3.0)
    assert ei.value.name == "DEADLINE"
    st = b.status()
    assert st.fault == Fault.DEADLINE and st.state == State.FAULT
    assert 5 <= st.deadline_misses <= 8
    clock.advance(0.02)
    dev.poll(clock())
    assert dev.core.code == b.u_to_code(0.0)        # ramped to safe


def test_realtime_stream_fifo_and_underrun() -> None:
    clock = FakeClock(auto_s=1e-3)
    b, dev, _ = framed(realtime=True, clock=clock, timeout_s=10.0)
    b.configure(BridgeConfig(sample_rate_hz=10_000))
    b.arm()
    r = b.stream(np.linspace(0.0, 2.0, 2000))
    assert len(r.y_um) == 2000 and r.count(SampleFlag.UNDERRUN) == 0
    assert max(r.fifo_levels) > 0
    assert b.status().underruns == 0 and b.status().state == State.ARMED
    # raw: one block without LAST, then the next arrives after the FIFO ran dry
    dec = FrameDecoder()
    codes = np.full(100, b.u_to_code(1.0), dtype="<u2").tobytes()
    dev.receive(encode_frame(Msg.STREAM, 1, m.encode_stream(7, codes, 0)), clock())
    clock.advance(0.05)                             # 500 ticks: the 100-sample block and then nothing
    out = dec.feed(dev.poll(clock()))
    assert [f.msg_type for f in out] == [Msg.BLOCK]
    out = dec.feed(dev.receive(encode_frame(Msg.STREAM, 2, m.encode_stream(8, codes, 1)), clock()))
    clock.advance(0.02)
    out += dec.feed(dev.poll(clock()))
    blk = m.decode_block([f for f in out if f.msg_type == Msg.BLOCK][0].payload, True)
    assert blk.flags[0] & SampleFlag.UNDERRUN and blk.flags_or & SampleFlag.UNDERRUN
    assert dev.core.status().underruns == 1


def test_realtime_fifo_overflow_is_refused() -> None:
    clock = FakeClock()
    b, dev, _ = framed(realtime=True, clock=clock, fifo_capacity=1024)
    b.configure(BridgeConfig(sample_rate_hz=10_000))
    b.arm()
    dec = FrameDecoder()
    codes = np.full(512, 20000, dtype="<u2").tobytes()
    replies = []
    for i in range(3):
        replies += dec.feed(dev.receive(encode_frame(Msg.STREAM, i, m.encode_stream(i, codes, 0)), clock()))
    (err,) = replies
    assert err.msg_type == Msg.ERROR and err.seq == 2
    code, req, state, fault, detail = m.ERROR.unpack(err.payload)
    assert (code, req, detail) == (Err.FIFO_OVERFLOW, Msg.STREAM, 0)


# ------------------------------------------------------------------- lifecycle
def _raw(dev: Any, t: int, seq: int, payload: bytes = b"") -> tuple[int, tuple]:
    (r,) = [f for f in FrameDecoder().feed(dev.receive(encode_frame(t, seq, payload), time.monotonic()))
            if f.msg_type != Msg.FAULT]
    assert r.seq == seq
    return r.msg_type, (m.ERROR.unpack(r.payload) if r.msg_type == Msg.ERROR else r.payload)


def test_device_refuses_out_of_lifecycle_commands() -> None:
    dev = make_device(seed=0)
    t, e = _raw(dev, Msg.ARM, 1)
    assert t == Msg.ERROR and e[0] == Err.NOT_HANDSHAKEN
    t, e = _raw(dev, Msg.HELLO, 2, m.HELLO.pack(0x0200))
    assert t == Msg.ERROR and e[0] == Err.VERSION and e[4] == 0x0100
    assert _raw(dev, Msg.HELLO, 3, m.HELLO.pack(0x0100))[0] == Msg.HELLO_ACK
    t, e = _raw(dev, Msg.ARM, 4)
    assert e[0] == Err.NOT_CONFIGURED
    t, e = _raw(dev, Msg.STREAM, 5, m.encode_stream(0, b"\x00\x30", 0))
    assert e[0] == Err.LIFECYCLE and e[2] == State.IDLE
    good = m.WireConfig(20000, 4096, 53248, m.SLEW_UNLIMITED, 1_000_000, 12288, 1000, 10, 0)
    bad = m.WireConfig(20000, 4096, 53248, m.SLEW_UNLIMITED, 1_000_000, 60000, 1000, 10, 0)
    t, e = _raw(dev, Msg.CONFIGURE, 6, m.encode_config(bad))
    assert e[0] == Err.CONFIG and m.WireConfig.FIELDS[e[4]] == "safe_code"
    assert _raw(dev, Msg.CONFIGURE, 7, m.encode_config(good))[0] == Msg.CONFIG_ACK
    t, e = _raw(dev, Msg.SERVO_OUT, 8, m.SERVO_OUT.pack(0, 20000))
    assert e[0] == Err.LIFECYCLE
    assert _raw(dev, Msg.ARM, 9) == (Msg.ACK, m.ACK.pack(Msg.ARM, State.ARMED))
    t, e = _raw(dev, Msg.CONFIGURE, 10, m.encode_config(good))
    assert e[0] == Err.LIFECYCLE and e[2] == State.ARMED
    t, p = _raw(dev, Msg.SERVO_BEGIN, 11)
    tick = m.SAMPLE.unpack(p)[0]
    t, e = _raw(dev, Msg.SERVO_OUT, 12, m.SERVO_OUT.pack(tick + 5, 20000))
    assert e[0] == Err.STALE_TICK
    t, p = _raw(dev, Msg.SERVO_OUT, 13, m.SERVO_OUT.pack(tick, 20000))
    assert t == Msg.SAMPLE and m.SAMPLE.unpack(p)[0] == tick + 1
    assert _raw(dev, Msg.DISARM, 14) == (Msg.ACK, m.ACK.pack(Msg.DISARM, State.CONFIGURED))
    assert dev.core.code == 12288                   # back at the safe code


def test_host_side_lifecycle_and_config_errors_name_the_problem() -> None:
    with open_bridge("twin://") as b:
        with pytest.raises(LifecycleError, match=r"arm\(\) needs a configuration"):
            b.arm()
        for bad, key in [(dict(u_max_v=20.0), "u_max_v"), (dict(safe_v=11.0), "safe_v"),
                         (dict(sample_rate_hz=10**6), "sample_rate_hz"), (dict(watchdog_s=0.0), "watchdog_s"),
                         (dict(u_min_v=5.0, u_max_v=4.0), "u_min_v"), (dict(max_deadline_misses=0), "max_deadline_misses"),
                         (dict(slew_v_per_s=-1.0), "slew_v_per_s")]:
            with pytest.raises(ConfigError, match=key):
                b.configure(BridgeConfig(**bad))
        assert b.phase == "open"
    with pytest.raises(ConfigError, match="colour"):
        open_bridge("twin://?colour=blue")
    with pytest.raises(ConfigError, match="unknown bridge URL scheme"):
        open_bridge("carrier-pigeon://x")


class InjectingTransport:
    """Puts a frame of an unknown type (and a stale reply) in front of every answer."""

    def __init__(self, inner: LoopTransport) -> None:
        self.inner = inner

    def write(self, data: bytes) -> None:
        self.inner.write(data)

    def read(self, timeout_s: float) -> bytes:
        data = self.inner.read(timeout_s)
        return (encode_frame(0x99, 0, b"??") + encode_frame(Msg.ACK, 200, m.ACK.pack(1, 1)) + data) if data else data

    def close(self) -> None:
        self.inner.close()


def test_host_drops_unknown_types_from_the_device_and_counts_them() -> None:
    link = FramedLink(InjectingTransport(LoopTransport(make_device(seed=0))))
    b = Bridge(link, "twin+framed://")
    b.configure(BridgeConfig(sample_rate_hz=RATE))
    b.arm()
    assert len(b.stream(np.zeros(600)).y_um) == 600
    assert link.stale_replies >= 2 * 4
    lc = b.link_counters
    assert lc["stale_replies"] == link.stale_replies and lc["crc"] == 0 and lc["good"] > 8
    b.close()


def test_block_and_per_sample_limiters_apply_the_same_rule() -> None:
    """§6 defines one clamp + slew rule: STREAM (vectorised) and SERVO (per tick) must agree."""
    rng = np.random.default_rng(4)
    u = np.clip(np.cumsum(rng.normal(0, 0.4, 800)) + 3.0, -2.9, 12.9)
    cfg = BridgeConfig(sample_rate_hz=RATE, u_min_v=-1.0, u_max_v=9.0, slew_v_per_s=2000.0)
    applied = []
    for mode in ("stream", "servo"):
        b = open_bridge("twin://?seed=3")
        b.configure(cfg)
        tw = spy(b._link.core)
        b.arm()
        if mode == "stream":
            flags = b.stream(u).flags.tolist()
        else:
            b.servo_begin()
            flags = [b.servo_step(x).flags for x in u]
            tw.codes = tw.codes[1:]                     # drop servo_begin's held sample
        applied.append((tw.codes[-len(u):], [f & 3 for f in flags]))
        b.close()
    assert applied[0] == applied[1]
    assert any(f & SampleFlag.SLEW_LIMITED for f in applied[0][1])
    assert any(f & SampleFlag.CLAMPED for f in applied[0][1])


def test_non_finite_outputs_are_refused_before_anything_is_sent() -> None:
    with open_bridge("twin://") as b:
        b.configure(BridgeConfig(sample_rate_hz=RATE))
        b.arm()
        tick = b.status().tick
        with pytest.raises(DataError, match=r"u_v\[2\] = nan"):
            b.stream([0.0, 1.0, float("nan")])
        b.servo_begin()
        with pytest.raises(DataError, match="not a finite voltage"):
            b.servo_step(float("inf"))
        assert b.servo_step(1.0).tick == tick + 1        # nothing was played before


def test_a_long_stream_keeps_feeding_the_watchdog() -> None:
    """Each block is a frame: a stream far longer than watchdog_s never trips it."""
    from piezo_hil.hal.twin import DirectLink
    clock = FakeClock(auto_s=0.01)                      # 10 ms of wall time per device clock reading
    b = Bridge(DirectLink(make_device(seed=0), clock), "twin://")
    b.configure(BridgeConfig(sample_rate_hz=50_000, watchdog_s=0.05))
    b.arm()
    t0 = clock.t
    r = b.stream(np.full(100_000, 1.0))               # 196 blocks
    assert clock.t - t0 > 1.0                          # far longer than the watchdog...
    assert len(r.y_um) == 100_000 and b.status().fault == Fault.NONE   # ...yet it was fed all along
    clock.advance(0.2)                                 # and a real silence does trip it
    with pytest.raises(FaultError, match="watchdog"):
        b.stream(np.full(10, 1.0))


def test_tick_counter_wraps_on_the_wire_not_on_the_host() -> None:
    b, dev, _ = framed()
    b.configure(BridgeConfig(sample_rate_hz=RATE))
    b.arm()
    dev.core.tick = 2**32 - 3                          # the u32 wire tick is about to wrap
    s = b.servo_begin()
    ticks = [s.tick] + [b.servo_step(1.0).tick for _ in range(6)]
    assert ticks == list(range(2**32 - 3, 2**32 + 4))
    b.servo_end()
    r = b.stream(np.zeros(10))
    assert r.first_tick == 2**32 + 4
