"""Frame layer of the bridge protocol (docs/protocol.md §2): COBS + CRC-32 + sequence number.

A packet is ``type u8 | seq u8 | length u16 LE | payload | crc32 u32 LE`` (CRC-32/ISO-HDLC,
``zlib.crc32``, over header and payload). On the wire it is COBS-encoded and followed by
one 0x00 delimiter. Both the host and the emulated firmware use this module.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from typing import NamedTuple

PROTOCOL_VERSION = 0x0100          # major 1, minor 0 (major must match)
MAX_PAYLOAD = 4096                 # bytes of message payload in one packet
HEADER = struct.Struct("<BBH")     # type, seq, payload length
CRC = struct.Struct("<I")
HEADER_SIZE = HEADER.size
OVERHEAD = HEADER.size + CRC.size  # 8 bytes around the payload
MAX_PACKET = MAX_PAYLOAD + OVERHEAD
# COBS adds one byte per 254 bytes (and one at the start); plus the delimiter.
MAX_ENCODED = MAX_PACKET + MAX_PACKET // 254 + 2

_pack_header = HEADER.pack
_pack_crc = CRC.pack
_unpack_header = HEADER.unpack_from
_unpack_crc = CRC.unpack_from
_crc32 = zlib.crc32


_BYTE = [bytes((i,)) for i in range(256)]


def py_cobs_encode(data: bytes) -> bytes:
    """Consistent-overhead byte stuffing (canonical form: no trailing 0x01 after a full group)."""
    parts = bytes(data).split(b"\x00")
    if len(data) < 254:
        # no part can reach a full 254-byte group: each is (length + 1) then its bytes
        return b"".join([_BYTE[len(p) + 1] + p for p in parts])
    out = bytearray()
    last = len(parts) - 1
    for i, part in enumerate(parts):
        n = len(part)
        pos = 0
        while n - pos >= 254:
            out.append(0xFF)
            out += part[pos:pos + 254]
            pos += 254
        if i == last and n > 0 and pos == n:
            break  # ended exactly on a full group: nothing implied, nothing to add
        out.append(n - pos + 1)
        out += part[pos:]
    return bytes(out)


def py_cobs_decode(enc: bytes) -> bytes:
    """Inverse of :func:`py_cobs_encode`. Raises ValueError on a zero byte or a truncated group."""
    n = len(enc)
    if b"\x00" in enc:
        raise ValueError("COBS frame contains a 0x00 byte")
    if b"\xff" not in enc:
        # no full groups: every group but the last ends in an implied zero
        groups = []
        add = groups.append
        i = 0
        while i < n:
            end = i + enc[i]
            add(enc[i + 1:end])
            i = end
        if i > n:
            raise ValueError(f"COBS frame truncated: last group needs {i - n} more bytes")
        return b"\x00".join(groups)
    out = bytearray()
    i = 0
    while i < n:
        c = enc[i]
        end = i + c
        if end > n:
            raise ValueError(f"COBS group at offset {i} needs {c - 1} bytes, frame has {n - i - 1}")
        out += enc[i + 1:end]
        i = end
        if c != 0xFF and i < n:
            out.append(0)
    return bytes(out)


try:  # the `cobs` package's C extension gives the same bytes (checked in the tests), ~15x faster
    from cobs import cobs as _cobs_c

    def _c_decode(enc: bytes) -> bytes:
        try:
            return _cobs_c.decode(enc)
        except _cobs_c.DecodeError as exc:
            raise ValueError(f"COBS: {exc}") from None

    cobs_encode = _cobs_c.encode
    cobs_decode = _c_decode
    COBS_IMPLEMENTATION = "cobs (C extension)"
except ImportError:  # pragma: no cover - depends on the environment
    cobs_encode = py_cobs_encode
    cobs_decode = py_cobs_decode
    COBS_IMPLEMENTATION = "pure Python"


def encode_packet(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """Header + payload + CRC, before byte stuffing."""
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise ValueError(f"payload of {n} bytes exceeds MAX_PAYLOAD={MAX_PAYLOAD}")
    body = _pack_header(msg_type, seq & 0xFF, n) + payload
    return body + _pack_crc(_crc32(body))


def encode_frame(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """One complete wire frame: COBS(packet) + 0x00."""
    return cobs_encode(encode_packet(msg_type, seq, payload)) + b"\x00"


class Frame(NamedTuple):
    """A decoded, CRC-checked packet."""

    msg_type: int
    seq: int
    payload: bytes


# Why a frame was dropped (index into FrameDecoder.counts).
BAD_FRAMING = "framing"     # COBS could not be decoded
BAD_SHORT = "short"         # shorter than header + CRC
BAD_LENGTH = "length"       # header length field disagrees with the packet
BAD_CRC = "crc"             # CRC mismatch
BAD_OVERSIZE = "oversize"   # more than MAX_ENCODED bytes before a delimiter


def decode_packet(packet: bytes) -> Frame:
    """Check and split one un-stuffed packet. Raises ValueError naming the defect (one of BAD_*)."""
    n = len(packet)
    if n < OVERHEAD:
        raise ValueError(BAD_SHORT)
    msg_type, seq, length = _unpack_header(packet, 0)
    if length != n - OVERHEAD or length > MAX_PAYLOAD:
        raise ValueError(BAD_LENGTH)
    if _unpack_crc(packet, n - 4)[0] != _crc32(memoryview(packet)[:n - 4]):
        raise ValueError(BAD_CRC)
    return _new_tuple(Frame, (msg_type, seq, packet[HEADER_SIZE:n - 4]))


_new_tuple = tuple.__new__


@dataclass
class DecoderCounts:
    """How many frames were accepted and why the others were dropped."""

    good: int = 0
    framing: int = 0
    short: int = 0
    length: int = 0
    crc: int = 0
    oversize: int = 0

    @property
    def bad(self) -> int:
        return self.framing + self.short + self.length + self.crc + self.oversize


class FrameDecoder:
    """Incremental decoder: feed bytes as they arrive, get whole checked frames back.

    Bad frames are dropped and counted by reason (docs/protocol.md §2.4); an empty frame
    (two delimiters in a row) is ignored silently, which lets a sender flush the line
    with a lone 0x00. Bytes beyond MAX_ENCODED without a delimiter are discarded up to
    the next delimiter and counted once as ``oversize``.
    """

    __slots__ = ("_buf", "_discarding", "counts", "last_error")

    def __init__(self) -> None:
        self._buf = bytearray()
        self._discarding = False
        self.counts = DecoderCounts()
        self.last_error = ""

    def feed(self, data: bytes) -> list[Frame]:
        n = len(data)
        if (n > 1 and data.find(b"\x00") == n - 1 and not self._buf and not self._discarding
                and n <= MAX_ENCODED + 1):
            # the usual case: exactly one whole frame
            try:
                fr = decode_packet(cobs_decode(data[:-1]))
            except ValueError as exc:
                reason = str(exc)
                self._drop(reason if reason in _REASONS else BAD_FRAMING)
                return []
            self.counts.good += 1
            return [fr]
        frames: list[Frame] = []
        buf = self._buf
        start = 0
        while True:
            z = data.find(b"\x00", start)
            if z < 0:
                chunk = data[start:]
                if not self._discarding:
                    buf += chunk
                    if len(buf) > MAX_ENCODED:
                        self._drop(BAD_OVERSIZE)
                        buf.clear()
                        self._discarding = True
                return frames
            if self._discarding:
                self._discarding = False
                start = z + 1
                continue
            if buf:
                buf += data[start:z]
                enc = bytes(buf)
                buf.clear()
            else:
                enc = data[start:z]
            start = z + 1
            if not enc:
                continue
            if len(enc) > MAX_ENCODED:
                self._drop(BAD_OVERSIZE)
                continue
            try:
                frames.append(decode_packet(cobs_decode(enc)))
            except ValueError as exc:
                reason = str(exc)
                self._drop(reason if reason in _REASONS else BAD_FRAMING)
                continue
            self.counts.good += 1

    @property
    def idle(self) -> bool:
        """No partial frame held: the next byte starts a new frame."""
        return not self._buf and not self._discarding

    def _drop(self, reason: str) -> None:
        setattr(self.counts, reason, getattr(self.counts, reason) + 1)
        self.last_error = reason

    def reset(self) -> None:
        """Forget a partial frame (after a link reset)."""
        self._buf.clear()
        self._discarding = False


_REASONS = frozenset((BAD_SHORT, BAD_LENGTH, BAD_CRC))
