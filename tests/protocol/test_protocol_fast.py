"""The servo hot path (piezo_hil.protocol.fast and its users) against the general framing.

The fast codecs must give the very bytes of ``encode_frame``, accept exactly the frames the
general decoder accepts, and hand everything else to it, so that bad frames are still counted
and nothing is answered twice or lost.
"""

from __future__ import annotations

import random

import pytest

from firmware_sim.firmware import make_device
from piezo_hil.errors import BridgeTimeoutError
from piezo_hil.hal import BridgeConfig
from piezo_hil.hal.base import Bridge
from piezo_hil.hal.framed import FramedLink
from piezo_hil.hal.loop import LoopTransport
from piezo_hil.protocol import fast
from piezo_hil.protocol import messages as m
from piezo_hil.protocol.framing import FrameDecoder, encode_frame
from piezo_hil.protocol.messages import Msg


def _ticks_and_codes(rng: random.Random, n: int) -> list[tuple[int, int, int]]:
    edge = [0, 1, 0xFF, 0x100, 0xFFFF, 0xFFFFFFFF]
    out = []
    for _ in range(n):
        seq = rng.choice([0, 255, rng.randrange(256)])
        tick = rng.choice(edge + [rng.randrange(1 << 32)])
        code = rng.choice([0, 0xFFFF, rng.randrange(1 << 16)])
        out.append((seq, tick, code))
    return out


def test_fast_encoders_give_the_bytes_of_encode_frame() -> None:
    rng = random.Random(11)
    for seq, tick, code in _ticks_and_codes(rng, 3000):
        assert fast.encode_servo_out(seq, tick, code) == encode_frame(Msg.SERVO_OUT, seq, m.SERVO_OUT.pack(tick, code))
        adc, flags = rng.randrange(1 << 16), rng.choice([0, 0x1F, rng.randrange(256)])
        assert fast.encode_sample(seq, tick, adc, code, flags) == encode_frame(
            Msg.SAMPLE, seq, m.SAMPLE.pack(tick, adc, code, flags))
        truth = rng.uniform(-5.0, 120.0)
        assert fast.encode_sample_truth(seq, tick, adc, code, flags, truth) == encode_frame(
            Msg.SAMPLE, seq, m.SAMPLE_TRUTH.pack(tick, adc, code, flags, truth))
    assert len(fast.encode_servo_out(0, 0, 0)) == fast.SERVO_OUT_WIRE
    assert len(fast.encode_sample(0, 0, 0, 0, 0)) == fast.SAMPLE_WIRE
    assert len(fast.encode_sample_truth(0, 0, 0, 0, 0, 0.0)) == fast.SAMPLE_TRUTH_WIRE


def test_fast_servo_out_decoder_accepts_exactly_what_the_general_decoder_accepts() -> None:
    rng = random.Random(12)
    for seq, tick, code in _ticks_and_codes(rng, 300):
        frame = fast.encode_servo_out(seq, tick, code)
        assert fast.decode_servo_out(frame) == (seq, tick, code)
        # every single-byte change, and random damage of the same length
        variants = [frame[:i] + bytes([v]) + frame[i + 1:] for i in range(len(frame)) for v in
                    (frame[i] ^ 0x01, frame[i] ^ 0x80, 0x00, rng.randrange(256))]
        variants += [rng.randbytes(len(frame) - 1) + b"\x00" for _ in range(20)]
        for bad in variants:
            got = fast.decode_servo_out(bad)
            general = FrameDecoder().feed(bad)
            if got is None:
                assert not (len(general) == 1 and general[0].msg_type == Msg.SERVO_OUT
                            and len(general[0].payload) == m.SERVO_OUT.size), bad.hex()
            else:
                (fr,) = general
                assert (fr.msg_type, fr.seq, *m.SERVO_OUT.unpack(fr.payload)) == (Msg.SERVO_OUT, *got)
    # other lengths, other types: not the fast path's business
    assert fast.decode_servo_out(fast.encode_servo_out(1, 2, 3)[:-1]) is None
    ping = encode_frame(Msg.PING, 1, b"\x07" * 6)
    assert len(ping) == fast.SERVO_OUT_WIRE and fast.decode_servo_out(ping) is None


def _servo_session(dev, pad: bytes, n: int, rng: random.Random, damage_every: int = 0) -> list[bytes]:
    """Drive HELLO..SERVO_BEGIN then ``n`` SERVO_OUT; ``pad`` before each frame (b"\\x00" forces
    the general decoder: an empty frame is ignored). Returns every reply's bytes."""
    cfg = m.WireConfig(20_000, 1000, 60000, 4000 << 16, 1_000_000, 20000, 1000, 10, 0)
    out = [dev.receive(encode_frame(Msg.HELLO, 0, m.HELLO.pack(0x0100)), 0.0),
           dev.receive(encode_frame(Msg.CONFIGURE, 1, m.encode_config(cfg)), 0.0),
           dev.receive(encode_frame(Msg.ARM, 2), 0.0),
           dev.receive(encode_frame(Msg.SERVO_BEGIN, 3), 0.0)]
    tick = m.SAMPLE.unpack(FrameDecoder().feed(out[-1])[0].payload)[0]
    for k in range(n):
        code = rng.choice([0, 0xFFFF, rng.randrange(1 << 16)])     # clamped and slew-limited too
        frame = fast.encode_servo_out((4 + k) & 0xFF, tick, code)
        if damage_every and k % damage_every == damage_every - 1:
            frame = frame[:5] + bytes([frame[5] ^ 0x10]) + frame[6:]
        reply = dev.receive(pad + frame, 0.0)
        out.append(reply)
        frames = FrameDecoder().feed(reply)
        if frames and frames[0].msg_type == Msg.SAMPLE:
            tick = m.SAMPLE.unpack(frames[0].payload)[0]
    out.append(dev.receive(encode_frame(Msg.STATUS_REQ, 9), 0.0))
    return out


def test_firmware_fast_path_answers_byte_for_byte_like_the_general_path() -> None:
    fast_out = _servo_session(make_device(seed=5), b"", 2000, random.Random(3))
    general_out = _servo_session(make_device(seed=5), b"\x00", 2000, random.Random(3))
    assert fast_out == general_out
    st = m.decode_status(FrameDecoder().feed(fast_out[-1])[0].payload)
    assert st.clamped > 0 and st.slew_limited > 0 and st.crc_errors == 0


def test_firmware_fast_path_drops_and_counts_a_damaged_servo_out() -> None:
    dev = make_device(seed=5)
    out = _servo_session(dev, b"", 40, random.Random(4), damage_every=10)
    ref = _servo_session(make_device(seed=5), b"\x00", 40, random.Random(4), damage_every=10)
    assert out == ref
    damaged = [r for r in out[4:-1] if not r]
    assert len(damaged) >= 4                      # a damaged frame gets no answer (§2.4) ...
    st = m.decode_status(FrameDecoder().feed(out[-1])[0].payload)
    assert st.crc_errors + st.framing_errors == 4  # ... and is counted
    assert dev.decoder.counts.bad == 4


class _Tamper:
    """Transport wrapper: damages the ``nth`` read, or prefixes every read with a 0x00."""

    def __init__(self, inner: LoopTransport, nth: int = -1, pad: bool = False) -> None:
        self.inner, self.nth, self.pad, self.reads = inner, nth, pad, 0

    def write(self, data: bytes) -> None:
        self.inner.write(data)

    def read(self, timeout_s: float) -> bytes:
        data = self.inner.read(timeout_s)
        if data:
            self.reads += 1
            if self.reads == self.nth:
                data = data[:3] + bytes([data[3] ^ 0x04]) + data[3 + 1:]
            if self.pad:
                data = b"\x00" + data
        return data

    def close(self) -> None:
        self.inner.close()


def _bridge(transport: object, truth: bool) -> Bridge:
    b = Bridge(FramedLink(transport, timeout_s=0.05), "test://")  # type: ignore[arg-type]
    b.configure(BridgeConfig(sample_rate_hz=20_000, slew_v_per_s=2e4, report_truth=truth))
    b.arm()
    return b


@pytest.mark.parametrize("truth", [False, True])
def test_host_fast_path_returns_what_the_general_decoder_returns(truth: bool) -> None:
    got = []
    for pad in (False, True):
        b = _bridge(_Tamper(LoopTransport(make_device(seed=8)), pad=pad), truth)
        s = b.servo_begin()
        samples = [s]
        for k in range(500):
            s = b.servo_step(2.0 + 6.0 * ((k * 37) % 11) / 10)
            samples.append(s)
        got.append((samples, b.true_position_um if truth else None))
        b.close()
    assert got[0] == got[1]


def test_host_fast_path_counts_a_damaged_sample_and_reports_the_timeout() -> None:
    t = _Tamper(LoopTransport(make_device(seed=8)))
    b = _bridge(t, truth=False)
    b.servo_begin()
    b.servo_step(1.0)
    t.nth = t.reads + 1                          # damage the next SAMPLE
    with pytest.raises(BridgeTimeoutError, match="servo_step"):
        b.servo_step(1.0)
    link = b._link
    assert isinstance(link, FramedLink)
    assert link.dec.counts.bad == 1 and link.dec.counts.good == 5
