"""Random and damaged bytes into the firmware and the host decoder: nothing crashes or hangs,
every bad frame is counted, every valid frame is answered (docs/protocol.md §2.4)."""

from __future__ import annotations

import random

from firmware_sim.firmware import make_device
from piezo_hil.protocol import messages as m
from piezo_hil.protocol.framing import MAX_ENCODED, FrameDecoder, encode_frame
from piezo_hil.protocol.messages import Err, Msg

N_RANDOM = 100_000


def _segments(data: bytes) -> int:
    return sum(1 for s in data.split(b"\x00") if s)


def _replies(dev, data: bytes, now: float = 0.0) -> list:
    return FrameDecoder().feed(dev.receive(data, now))


def _hello(dev, seq: int = 0) -> list:
    return _replies(dev, encode_frame(Msg.HELLO, seq, m.HELLO.pack(0x0100)))


def test_random_bytes_into_firmware_and_host_decoder() -> None:
    rng = random.Random(20261213)
    dev = make_device(seed=0)
    host = FrameDecoder()
    segments = 0
    answered = 0
    for i in range(N_RANDOM):
        n = rng.randrange(0, 48)
        data = rng.randbytes(n) + b"\x00"        # each string ends its own frame attempt
        segments += _segments(data)
        out = dev.receive(data, 0.0)
        answered += len(FrameDecoder().feed(out))
        host.feed(data)
    c = dev.decoder.counts
    # each non-empty segment was either a good frame or counted as bad, by reason
    assert c.good + c.bad == segments
    assert host.counts.good + host.counts.bad == segments
    assert c.crc + c.framing + c.short + c.length > 0.9 * segments
    # a good frame among random bytes is answered, a bad one never is
    assert answered == c.good
    # the device still works and reports what it dropped
    (ack,) = _hello(dev, 3)
    assert ack.msg_type == Msg.HELLO_ACK and ack.seq == 3
    (st,) = _replies(dev, encode_frame(Msg.STATUS_REQ, 4))
    s = m.decode_status(st.payload)
    assert s.crc_errors == c.crc and s.framing_errors == c.framing + c.short + c.length
    assert s.last_error in (Err.CRC, Err.FRAMING, Err.OVERSIZE)


def test_random_valid_frames_each_get_exactly_one_reply() -> None:
    """CRC-correct frames with random types and payloads: answered (reply or ERROR), never dropped."""
    rng = random.Random(7)
    dev = make_device(seed=0)
    _hello(dev)
    kinds: dict[int, int] = {}
    for i in range(5000):
        t = rng.randrange(256)
        if t in (Msg.PING,):
            continue
        payload = rng.randbytes(rng.choice((0, 1, 2, 6, 9, 26, rng.randrange(64))))
        got = _replies(dev, encode_frame(t, i & 0xFF, payload))
        replies = [g for g in got if g.msg_type != Msg.FAULT]
        assert len(replies) == 1, (t, payload)
        assert replies[0].seq == i & 0xFF
        kinds[replies[0].msg_type] = kinds.get(replies[0].msg_type, 0) + 1
    assert kinds[Msg.ERROR] > 4000


def test_damaged_frames_counted_by_reason() -> None:
    rng = random.Random(11)
    dev = make_device(seed=0)
    good = encode_frame(Msg.STATUS_REQ, 1)
    # corrupted: flip one bit somewhere before the delimiter (never make a 0x00)
    n_corrupt = 0
    for _ in range(500):
        k = rng.randrange(len(good) - 1)
        b = bytearray(good)
        b[k] ^= 1 << rng.randrange(8)
        if b[k] == 0:
            continue
        assert dev.receive(bytes(b), 0.0) == b""
        n_corrupt += 1
    c = dev.decoder.counts
    assert c.bad == n_corrupt and c.good == 0
    # truncated: every proper prefix, terminated
    before = c.bad
    for k in range(1, len(good) - 1):
        assert dev.receive(good[:k] + b"\x00", 0.0) == b""
    assert c.bad == before + len(good) - 2
    # oversized: a frame longer than the limit, fed in pieces, then a good frame
    dev.receive(b"\x01" * (MAX_ENCODED // 2), 0.0)
    dev.receive(b"\x01" * (MAX_ENCODED // 2 + 10), 0.0)
    out = dev.receive(b"\x01" * 5 + b"\x00" + good, 0.0)
    assert c.oversize == 1
    (st,) = FrameDecoder().feed(out)
    assert st.msg_type == Msg.STATUS and m.decode_status(st.payload).oversize_frames == 1


def test_unknown_message_type_is_answered_with_error() -> None:
    dev = make_device(seed=0)
    _hello(dev)
    (r,) = _replies(dev, encode_frame(0x42, 9, b"xyz"))
    code, req, state, fault, detail = m.ERROR.unpack(r.payload)
    assert (r.msg_type, r.seq, code, req, detail) == (Msg.ERROR, 9, Err.UNKNOWN_TYPE, 0x42, 0x42)
    # a device→host type sent to the device is unknown to it too
    (r,) = _replies(dev, encode_frame(Msg.SAMPLE, 10, bytes(9)))
    assert m.ERROR.unpack(r.payload)[0] == Err.UNKNOWN_TYPE


def test_wrong_payload_size_is_a_length_error() -> None:
    dev = make_device(seed=0)
    _hello(dev)
    (r,) = _replies(dev, encode_frame(Msg.ARM, 1, b"\x00"))
    assert m.ERROR.unpack(r.payload)[0] == Err.LENGTH
    (r,) = _replies(dev, encode_frame(Msg.STREAM, 2, m.STREAM_HEAD.pack(0, 5, 0) + bytes(4)))
    assert m.ERROR.unpack(r.payload)[0] == Err.LENGTH


def test_host_decoder_in_random_chunks_resynchronises() -> None:
    rng = random.Random(5)
    frames = [encode_frame(Msg.PONG, i & 0xFF, rng.randbytes(rng.randrange(40))) for i in range(300)]
    garbage = [rng.randbytes(rng.randrange(1, 30)) + b"\x00" for _ in range(300)]
    stream = b"".join(g + f for g, f in zip(garbage, frames))
    dec = FrameDecoder()
    got = []
    i = 0
    while i < len(stream):
        k = rng.randrange(1, 64)
        got += dec.feed(stream[i:i + k])
        i += k
    # every good frame was recovered, in order, and every garbage segment counted
    expected = [FrameDecoder().feed(f)[0] for f in frames]
    assert [f for f in got if f.msg_type == Msg.PONG] == expected
    assert dec.counts.bad == sum(_segments(g) for g in garbage)


def test_firmware_bug_goes_safe_instead_of_crashing() -> None:
    dev = make_device(seed=0)
    _hello(dev)
    cfg = m.WireConfig(20000, 4096, 53248, m.SLEW_UNLIMITED, 1_000_000, 12288, 1000, 10, 0)
    _replies(dev, encode_frame(Msg.CONFIGURE, 1, m.encode_config(cfg)))
    _replies(dev, encode_frame(Msg.ARM, 2))

    def broken(*a: object) -> None:
        raise ZeroDivisionError("simulated firmware bug")

    dev.core.stream = broken  # type: ignore[method-assign]
    got = _replies(dev, encode_frame(Msg.STREAM, 3, m.encode_stream(0, b"\x00\x30", 1)))
    err = [g for g in got if g.msg_type == Msg.ERROR][0]
    code, req, state, fault, detail = m.ERROR.unpack(err.payload)
    assert (code, req, state, fault) == (Err.FAULTED, Msg.STREAM, 5, 4)
    assert any(g.msg_type == Msg.FAULT for g in got)
    assert dev.core.code == 12288                       # ramped to the safe code


class HostileTransport:
    """A 'device' that answers every request with the awaited reply type and echoed seq, but a
    random payload (sometimes the right size, sometimes not): the host must fail typed, never crash."""

    REPLY = {Msg.CONFIGURE: (Msg.CONFIG_ACK, m.CONFIG.size), Msg.ARM: (Msg.ACK, 2), Msg.DISARM: (Msg.ACK, 2),
             Msg.STATUS_REQ: (Msg.STATUS, m.STATUS.size), Msg.SERVO_BEGIN: (Msg.SAMPLE, 13),
             Msg.SERVO_OUT: (Msg.SAMPLE, 13), Msg.SERVO_END: (Msg.ACK, 2), Msg.STREAM: (Msg.BLOCK, 13 + 7 * 8),
             Msg.CLEAR_FAULT: (Msg.ACK, 2)}

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng
        self.real = make_device(seed=0)
        self.out = b""

    def write(self, data: bytes) -> None:
        (fr,) = FrameDecoder().feed(data)
        if fr.msg_type == Msg.HELLO:
            self.out += self.real.receive(data, 0.0)
            return
        t, size = self.REPLY[fr.msg_type]
        n = size if self.rng.random() < 0.5 else self.rng.randrange(0, 80)
        self.out += encode_frame(t, fr.seq, self.rng.randbytes(n))

    def read(self, timeout_s: float) -> bytes:
        data, self.out = self.out, b""
        return data

    def close(self) -> None:
        pass


def test_hostile_replies_give_typed_errors_only() -> None:
    import numpy as np

    from piezo_hil.errors import PiezoHilError
    from piezo_hil.hal import Bridge, BridgeConfig
    from piezo_hil.hal.framed import FramedLink

    rng = random.Random(99)
    typed = 0
    for i in range(400):
        b = Bridge(FramedLink(HostileTransport(rng), timeout_s=0.001), "hostile://")
        try:
            b.configure(BridgeConfig(sample_rate_hz=20_000))
            b.arm()
            b.stream(np.zeros(8))
            b.servo_begin()
            for _ in range(5):
                b.servo_step(1.0)
            b.status()
        except PiezoHilError:
            typed += 1
        b.close()
    assert typed > 300
