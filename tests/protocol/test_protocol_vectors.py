"""The byte-level test vectors of docs/protocol.md §10, and codec round trips."""

from __future__ import annotations

import random
import struct
import zlib

import pytest

from piezo_hil.protocol import messages as m
from piezo_hil.protocol import framing
from piezo_hil.protocol.framing import (
    MAX_PAYLOAD,
    FrameDecoder,
    decode_packet,
    encode_frame,
    encode_packet,
    py_cobs_decode,
    py_cobs_encode,
)
from piezo_hil.protocol.messages import Msg

H = bytes.fromhex

COBS_VECTORS = [
    (H("00"), H("01 01")),
    (H("00 00"), H("01 01 01")),
    (H("11 22 00 33"), H("03 11 22 02 33")),
    (H("11 22 33 44"), H("05 11 22 33 44")),
    (H("11 00 00 00"), H("02 11 01 01 01")),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
]


# The pure-Python codec always; the one framing uses (the `cobs` C extension where installed) too.
IMPLS = {"python": (py_cobs_encode, py_cobs_decode), "in use": (framing.cobs_encode, framing.cobs_decode)}


@pytest.fixture(params=sorted(IMPLS))
def cobs_impl(request: pytest.FixtureRequest) -> tuple:
    return IMPLS[request.param]


@pytest.mark.parametrize("data,enc", COBS_VECTORS)
def test_cobs_vectors(data: bytes, enc: bytes, cobs_impl: tuple) -> None:
    encode, decode = cobs_impl
    assert encode(data) == enc
    assert decode(enc) == data


def test_cobs_decoder_accepts_trailing_01_group(cobs_impl: tuple) -> None:
    # non-canonical form of 254 non-zero bytes: FF + data + 01
    assert cobs_impl[1](b"\xff" + bytes(range(1, 255)) + b"\x01") == bytes(range(1, 255))


def test_cobs_decoders_reject_bad_groups(cobs_impl: tuple) -> None:
    for bad in (b"\x05\x01", b"\x01\x00\x01", b"\x03\x11"):
        with pytest.raises(ValueError):
            cobs_impl[1](bad)


def test_cobs_round_trip_random() -> None:
    rng = random.Random(3)
    for _ in range(600):
        n = rng.randrange(0, 1200)
        data = bytes(rng.choice((0, 0, 255, 1 + rng.randrange(255))) for _ in range(n))
        enc = py_cobs_encode(data)
        assert b"\x00" not in enc
        assert py_cobs_decode(enc) == data
        assert len(enc) <= n + n // 254 + 1
        assert framing.cobs_encode(data) == enc and framing.cobs_decode(enc) == data


def test_crc_check_value() -> None:
    assert zlib.crc32(b"123456789") == 0xCBF43926


VECTORS = [
    (Msg.HELLO, 0, m.HELLO.pack(0x0100), "01 00 02 00 00 01 1b 8a 90 a7", "02 01 02 02 01 06 01 1b 8a 90 a7 00"),
    (Msg.ARM, 5, b"", "03 05 00 00 19 b2 3a 35", "03 03 05 01 05 19 b2 3a 35 00"),
    (Msg.SERVO_OUT, 7, m.SERVO_OUT.pack(1000, 0x3000), "07 07 06 00 e8 03 00 00 00 30 d2 c4 36 38",
     "04 07 07 06 03 e8 03 01 01 06 30 d2 c4 36 38 00"),
    (Msg.SAMPLE, 7, m.SAMPLE.pack(1001, 0x8190, 0x3000, 0), "86 07 09 00 e9 03 00 00 90 81 00 30 00 ac 9b 91 43",
     "04 86 07 09 03 e9 03 01 03 90 81 02 30 05 ac 9b 91 43 00"),
    (Msg.SAMPLE, 7, m.SAMPLE_TRUTH.pack(1001, 0x8190, 0x3000, 1, 0.5),
     "86 07 0d 00 e9 03 00 00 90 81 00 30 01 00 00 00 3f 2f e4 4a 51",
     "04 86 07 0d 03 e9 03 01 03 90 81 03 30 01 01 01 06 3f 2f e4 4a 51 00"),
    (Msg.CONFIGURE, 1, m.encode_config(m.WireConfig(50000, 4096, 53248, 0xFFFFFFFF, 1000000, 12288, 50000, 10, 1)),
     "02 01 1a 00 50 c3 00 00 00 10 00 d0 ff ff ff ff 40 42 0f 00 00 30 50 c3 00 00 0a 00 01 00 aa c4 d8 4a",
     "04 02 01 1a 03 50 c3 01 01 02 10 09 d0 ff ff ff ff 40 42 0f 01 04 30 50 c3 01 02 0a 02 01 05 aa c4 d8 4a 00"),
    (Msg.STREAM, 2, m.STREAM_HEAD.pack(0, 3, 1) + struct.pack("<3H", 12288, 12289, 12290),
     "05 02 0d 00 00 00 00 00 03 00 01 00 30 01 30 02 30 72 15 0c f0",
     "04 05 02 0d 01 01 01 01 02 03 02 01 0a 30 01 30 02 30 72 15 0c f0 00"),
    (Msg.ERROR, 2, m.ERROR.pack(7, 5, 1, 0, 1), "ff 02 06 00 07 05 01 00 01 00 8f 77 16 9e",
     "04 ff 02 06 04 07 05 01 02 01 05 8f 77 16 9e 00"),
    (Msg.FAULT, 0, m.FAULT.pack(1, 5, 123456, 1500), "ee 00 08 00 01 05 40 e2 01 00 dc 05 7e fe 23 ef",
     "02 ee 02 08 06 01 05 40 e2 01 07 dc 05 7e fe 23 ef 00"),
    (Msg.STATUS_REQ, 255, b"", "09 ff 00 00 7b a4 d4 e2", "03 09 ff 01 05 7b a4 d4 e2 00"),
]


@pytest.mark.parametrize("t,seq,payload,packet,frame", VECTORS)
def test_message_vectors(t: int, seq: int, payload: bytes, packet: str, frame: str) -> None:
    assert encode_packet(t, seq, payload) == H(packet)
    assert encode_frame(t, seq, payload) == H(frame)
    (fr,) = FrameDecoder().feed(H(frame))
    assert (fr.msg_type, fr.seq, fr.payload) == (t, seq, payload)


def test_all_vectors_in_one_stream_with_arbitrary_splits() -> None:
    stream = b"".join(H(v[4]) for v in VECTORS)
    rng = random.Random(1)
    dec = FrameDecoder()
    got = []
    i = 0
    while i < len(stream):
        k = rng.randrange(1, 9)
        got += dec.feed(stream[i:i + k])
        i += k
    assert [(f.msg_type, f.seq, f.payload) for f in got] == [(v[0], v[1], v[2]) for v in VECTORS]
    assert dec.counts.bad == 0


def test_codecs_round_trip() -> None:
    info = m.DeviceInfo(0x0100, 0x0102, "vendor", "model-x", "SN1", 16, 16, 4096, 512, 1000, 100000,
                        3, -3.0, 16 / 65536, -10.0, 20 / 65536, 0.0, 1.2)
    assert m.decode_device_info(m.encode_device_info(info)) == info
    c = m.WireConfig(50000, 1, 65535, 123456, 2000, 7, 3, 9, 1)
    assert m.decode_config(m.encode_config(c)) == c
    st = m.Status(*range(1, 18))
    assert m.decode_status(m.encode_status(st)) == st
    blk = m.encode_block(9, 77, 5, 1, struct.pack("<2H", 1, 65535), b"\x00\x01", struct.pack("<2f", 1.5, -2.0))
    r = m.decode_block(blk, True)
    assert (r.block_id, r.first_tick, r.fifo_level, r.flags_or) == (9, 77, 5, 1)
    assert bytes(r.adc_codes) == struct.pack("<2H", 1, 65535) and r.flags == b"\x00\x01"
    with pytest.raises(ValueError, match="must be"):
        m.decode_block(blk, False)


def test_packet_defects_are_named() -> None:
    good = encode_packet(Msg.PING, 1, b"abc")
    assert decode_packet(good).payload == b"abc"
    with pytest.raises(ValueError, match="crc"):
        decode_packet(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(ValueError, match="length"):
        decode_packet(good[:3] + b"\x09" + good[4:])
    with pytest.raises(ValueError, match="short"):
        decode_packet(good[:5])
    with pytest.raises(ValueError, match="MAX_PAYLOAD"):
        encode_packet(Msg.PING, 0, bytes(MAX_PAYLOAD + 1))
    # the largest payload goes through
    big = encode_frame(Msg.PING, 0, bytes(MAX_PAYLOAD))
    assert FrameDecoder().feed(big)[0].payload == bytes(MAX_PAYLOAD)
