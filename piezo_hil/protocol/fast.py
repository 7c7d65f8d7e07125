"""Hot-path codecs for the servo messages: SERVO_OUT (host → device) and SAMPLE (device → host).

The bytes are exactly those of :func:`~piezo_hil.protocol.framing.encode_frame` and the checks
those of :class:`~piezo_hil.protocol.framing.FrameDecoder` (docs/protocol.md §2, §7); only the
work per frame is smaller:

* header, payload and CRC are one precompiled ``struct.Struct`` each way;
* a received packet is checked with the CRC-32 residue: the CRC-32/ISO-HDLC of a packet
  *including* its little-endian CRC is always :data:`CRC_RESIDUE`, so no slice is made to check it;
* COBS is the C extension's when it is installed (``framing.COBS_IMPLEMENTATION``). COBS adds
  exactly one byte to a packet shorter than 254 bytes, so every servo frame has a fixed size
  on the wire (:data:`SERVO_OUT_WIRE`, :data:`SAMPLE_WIRE`, :data:`SAMPLE_TRUTH_WIRE`).

A decoder returns ``None`` for anything that is not exactly one good frame of its type; the
caller then hands the same bytes to the general :class:`FrameDecoder`, which counts and reports
the defect as the spec says. So the fast path can accept only good frames, never drop one.
"""

from __future__ import annotations

import struct
import zlib

from piezo_hil.protocol import framing as _f
from piezo_hil.protocol import messages as _m

__all__ = [
    "CRC_RESIDUE", "SERVO_OUT_WIRE", "SAMPLE_WIRE", "SAMPLE_TRUTH_WIRE",
    "encode_servo_out", "decode_servo_out", "encode_sample", "encode_sample_truth",
    "SAMPLE_PACKET", "SAMPLE_TRUTH_PACKET", "cobs_decode_raw",
]

#: zlib.crc32(packet + crc32(packet).to_bytes(4, "little")) for every packet
CRC_RESIDUE = 0x2144DF1C

_crc32 = zlib.crc32
_pack_crc = _f.CRC.pack
_cobs_encode = _f.cobs_encode


def _packet(payload: struct.Struct) -> tuple[struct.Struct, struct.Struct]:
    """(header + payload, header + payload + crc) structs for one fixed payload layout."""
    fmt = payload.format.lstrip("<")
    return struct.Struct("<BBH" + fmt), struct.Struct("<BBH" + fmt + "I")


_SERVO_OUT_BODY, SERVO_OUT_PACKET = _packet(_m.SERVO_OUT)
_SAMPLE_BODY, SAMPLE_PACKET = _packet(_m.SAMPLE)
_SAMPLE_TRUTH_BODY, SAMPLE_TRUTH_PACKET = _packet(_m.SAMPLE_TRUTH)

# a packet under 254 bytes gains one COBS code byte, then the 0x00 delimiter
SERVO_OUT_WIRE = SERVO_OUT_PACKET.size + 2
SAMPLE_WIRE = SAMPLE_PACKET.size + 2
SAMPLE_TRUTH_WIRE = SAMPLE_TRUTH_PACKET.size + 2

_T_SERVO_OUT = int(_m.Msg.SERVO_OUT)
_T_SAMPLE = int(_m.Msg.SAMPLE)
_N_SERVO_OUT = _m.SERVO_OUT.size
_N_SAMPLE = _m.SAMPLE.size
_N_SAMPLE_TRUTH = _m.SAMPLE_TRUTH.size
_pack_so = _SERVO_OUT_BODY.pack
_pack_s = _SAMPLE_BODY.pack
_pack_st = _SAMPLE_TRUTH_BODY.pack
_unpack_so = SERVO_OUT_PACKET.unpack

try:
    from cobs import cobs as _cobs_c

    _raw_decode = _cobs_c.decode
    _DecodeError: type[Exception] = _cobs_c.DecodeError
except ImportError:  # pragma: no cover - depends on the environment
    _raw_decode = _f.py_cobs_decode
    _DecodeError = ValueError


def cobs_decode_raw(enc: bytes) -> bytes | None:
    """COBS-decode ``enc`` (no delimiter); ``None`` if it is not valid COBS."""
    try:
        return _raw_decode(enc)
    except _DecodeError:
        return None


def encode_servo_out(seq: int, tick32: int, code: int) -> bytes:
    """The wire frame of SERVO_OUT(tick, code) with sequence number ``seq`` (0..255)."""
    body = _pack_so(_T_SERVO_OUT, seq, _N_SERVO_OUT, tick32, code)
    return _cobs_encode(body + _pack_crc(_crc32(body))) + b"\x00"


def decode_servo_out(data: bytes) -> tuple[int, int, int] | None:
    """``(seq, tick32, code)`` if ``data`` is exactly one good SERVO_OUT frame, else ``None``."""
    if len(data) != SERVO_OUT_WIRE or data[-1] != 0:
        return None
    try:
        pkt = _raw_decode(data[:-1])
    except _DecodeError:
        return None
    if len(pkt) != SERVO_OUT_PACKET.size or _crc32(pkt) != CRC_RESIDUE:
        return None
    t, seq, n, tick, code, _crc = _unpack_so(pkt)
    if t != _T_SERVO_OUT or n != _N_SERVO_OUT:
        return None
    return seq, tick, code


def encode_sample(seq: int, tick32: int, adc: int, applied: int, flags: int) -> bytes:
    """The wire frame of SAMPLE (no true position)."""
    body = _pack_s(_T_SAMPLE, seq, _N_SAMPLE, tick32, adc, applied, flags)
    return _cobs_encode(body + _pack_crc(_crc32(body))) + b"\x00"


def encode_sample_truth(seq: int, tick32: int, adc: int, applied: int, flags: int, truth_um: float) -> bytes:
    """The wire frame of SAMPLE with the true position (REPORT_TRUTH)."""
    body = _pack_st(_T_SAMPLE, seq, _N_SAMPLE_TRUTH, tick32, adc, applied, flags, truth_um)
    return _cobs_encode(body + _pack_crc(_crc32(body))) + b"\x00"
