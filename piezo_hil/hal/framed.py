"""A bridge over any byte Transport: the host side of docs/protocol.md's framing.

Used by ``serial://`` and ``socket://`` (pyserial), ``usb://`` (pyusb) and ``twin+framed://``
(the in-process loop). Requests carry a sequence number the reply echoes; a reply with the
wrong sequence number is a stale answer to an earlier request and is dropped and counted.
"""

from __future__ import annotations

import math
import struct
import time
import zlib
from collections import deque
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from piezo_hil.errors import BridgeConnectionError, BridgeTimeoutError, ProtocolError
from piezo_hil.protocol import fast
from piezo_hil.protocol import messages as m
from piezo_hil.protocol.framing import PROTOCOL_VERSION, Frame, FrameDecoder, encode_frame
from piezo_hil.protocol.messages import Cap, DeviceInfo, Msg, StreamFlag, WireConfig

from .base import BlockReplyArrays, device_error, fault_error

_SAMPLE = m.SAMPLE.unpack
_SAMPLE_T = m.SAMPLE_TRUTH.unpack
_NAN = float("nan")
# servo hot path (piezo_hil.protocol.fast): same bytes as encode_frame / FrameDecoder
_enc_servo_out = fast.encode_servo_out
_cobs_raw = fast.cobs_decode_raw
_crc32 = zlib.crc32
_RESIDUE = fast.CRC_RESIDUE
_SAMPLE_WIRE = fast.SAMPLE_WIRE
_SAMPLE_TRUTH_WIRE = fast.SAMPLE_TRUTH_WIRE
_SAMPLE_PACKET = fast.SAMPLE_PACKET.unpack
_SAMPLE_T_PACKET = fast.SAMPLE_TRUTH_PACKET.unpack
_SAMPLE_SIZE = fast.SAMPLE_PACKET.size
_SAMPLE_TRUTH_SIZE = fast.SAMPLE_TRUTH_PACKET.size
_T_SAMPLE = int(Msg.SAMPLE)
_N_SAMPLE = m.SAMPLE.size
_N_SAMPLE_T = m.SAMPLE_TRUTH.size


def _decoded(fn: Callable[[bytes], Any], payload: bytes, what: str) -> Any:
    """Decode a reply payload; a wrong size or layout is a ProtocolError naming the message."""
    try:
        return fn(payload)
    except (struct.error, ValueError, UnicodeError) as e:
        raise ProtocolError(f"{what} malformed ({len(payload)} bytes): {e}") from None


def _check_info(i: DeviceInfo) -> None:
    """A handshake the host cannot work with is a ProtocolError naming the field (§3)."""
    max_block = (m.MAX_PAYLOAD - m.BLOCK_HEAD.size) // 7
    checks = {
        "dac_bits": 1 <= i.dac_bits <= 16, "adc_bits": 1 <= i.adc_bits <= 16,
        "min_rate_hz": 1 <= i.min_rate_hz <= i.max_rate_hz,
        "max_block": 1 <= i.max_block <= max_block, "fifo_capacity": i.fifo_capacity >= i.max_block,
        "dac_v_per_code": math.isfinite(i.dac_v_per_code) and i.dac_v_per_code > 0,
        "adc_v_per_code": math.isfinite(i.adc_v_per_code) and i.adc_v_per_code > 0,
        "sensor_um_per_v": math.isfinite(i.sensor_um_per_v) and i.sensor_um_per_v != 0,
        "dac_v0": math.isfinite(i.dac_v0), "adc_v0": math.isfinite(i.adc_v0),
        "sensor_um0": math.isfinite(i.sensor_um0),
    }
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise ProtocolError(f"handshake: the bridge reported unusable {', '.join(bad)}")


class Transport(Protocol):
    def write(self, data: bytes) -> None: ...
    def read(self, timeout_s: float) -> bytes: ...
    def close(self) -> None: ...


class FramedLink:
    """Message-level calls over a byte transport (implements ``hal.base.Link``)."""

    def __init__(self, transport: Transport, timeout_s: float = 1.0) -> None:
        self.t = transport
        self.timeout_s = timeout_s
        self.dec = FrameDecoder()
        self._frames: deque[Frame] = deque()
        self._seq = 0
        self._block_id = 0
        self.info: DeviceInfo | None = None
        self.realtime = False
        self._truth = False
        self._wire: WireConfig | None = None
        self._last_truth: float | None = None
        self.stale_replies = 0       # replies whose seq matched no outstanding request
        self.faults_seen: list[int] = []
        self._closed = False
        self._tick_ref: int | None = None

    # ------------------------------------------------------------------ low level
    def _send(self, t: int, payload: bytes = b"", what: str = "") -> int:
        seq = self._seq
        self._seq = (seq + 1) & 0xFF
        try:
            self.t.write(encode_frame(t, seq, payload))
        except BridgeConnectionError as e:
            raise BridgeConnectionError(self._lost_text(what or Msg(t).name, str(e))) from e
        return seq

    def _next(self, deadline: float, what: str) -> Frame:
        frames = self._frames
        while not frames:
            left = deadline - time.monotonic()
            try:
                # look once more even when the time is up: a reply that arrived while this
                # process was not running is not late
                data = self.t.read(left if left > 0 else 0.0)
            except BridgeConnectionError as e:
                raise BridgeConnectionError(self._lost_text(what, str(e))) from e
            if data:
                frames.extend(self.dec.feed(data))
            if not frames and left <= 0:
                raise BridgeTimeoutError(f"{what}: no answer from the bridge within {self.timeout_s:g} s. "
                                         + self._safety_note())
        return frames.popleft()

    def _lost_text(self, what: str, why: str) -> str:
        return f"{what}: link to the bridge lost ({why}). " + self._safety_note()

    def _safety_note(self) -> str:
        w, i = self._wire, self.info
        if w is None or i is None:
            return "The bridge was not armed."
        safe_v = i.dac_v0 + w.safe_code * i.dac_v_per_code
        return (f"If it was armed, its watchdog ({w.watchdog_us / 1e6:g} s) faults it and ramps the "
                f"output to the safe {safe_v:.3f} V within {w.safe_ramp_us / 1e6:g} s.")

    def _request(self, t: Msg, payload: bytes, expect: Msg, what: str, fault_raises: bool = True) -> Frame:
        seq = self._send(t, payload, what)
        deadline = time.monotonic() + self.timeout_s
        while True:
            fr = self._next(deadline, what)
            if fr.seq == seq and fr.msg_type == expect:
                return fr
            self._other(fr, seq, what, fault_raises)

    def _other(self, fr: Frame, seq: int, what: str, fault_raises: bool) -> None:
        """A frame that is not the awaited reply: an error, a fault, or stale."""
        if fr.msg_type == Msg.ERROR and fr.seq == seq:
            if len(fr.payload) != m.ERROR.size:
                raise ProtocolError(f"{what}: malformed ERROR reply ({len(fr.payload)} bytes)")
            code, _req, state, fault, detail = m.ERROR.unpack(fr.payload)
            raise device_error(code, what, state, fault, detail)
        if fr.msg_type == Msg.FAULT:
            fault = fr.payload[0] if fr.payload else 0
            self.faults_seen.append(fault)
            if fault_raises:
                raise fault_error(fault, f"{what}: the bridge faulted")
            return
        self.stale_replies += 1

    # ------------------------------------------------------------------ Link API
    def hello(self) -> DeviceInfo:
        fr = self._request(Msg.HELLO, m.HELLO.pack(PROTOCOL_VERSION), Msg.HELLO_ACK, "handshake", False)
        try:
            info = m.decode_device_info(fr.payload)
        except Exception as e:
            raise ProtocolError(f"handshake: malformed HELLO_ACK ({len(fr.payload)} bytes): {e}") from e
        if info.protocol_version >> 8 != PROTOCOL_VERSION >> 8:
            raise ProtocolError(f"handshake: bridge speaks protocol {info.protocol_version >> 8}.x, "
                                f"host {PROTOCOL_VERSION >> 8}.x")
        _check_info(info)
        self.info = info
        self.realtime = bool(info.capabilities & Cap.REALTIME)
        return info

    def configure(self, c: WireConfig) -> WireConfig:
        fr = self._request(Msg.CONFIGURE, m.encode_config(c), Msg.CONFIG_ACK, "configure", False)
        applied = _decoded(m.decode_config, fr.payload, "configure: CONFIG_ACK")
        self._wire = applied
        self._truth = bool(applied.flags & m.ConfigFlag.REPORT_TRUTH)
        return applied

    def _cmd(self, t: Msg, what: str, fault_raises: bool = True) -> int:
        fr = self._request(t, b"", Msg.ACK, what, fault_raises)
        return _decoded(m.ACK.unpack, fr.payload, f"{what}: ACK")[1]

    def arm(self) -> int:
        return self._cmd(Msg.ARM, "arm")

    def disarm(self) -> int:
        return self._cmd(Msg.DISARM, "disarm", False)

    def clear_fault(self) -> int:
        return self._cmd(Msg.CLEAR_FAULT, "clear_fault", False)

    def servo_end(self) -> int:
        return self._cmd(Msg.SERVO_END, "servo_end")

    def status(self) -> m.Status:
        fr = self._request(Msg.STATUS_REQ, b"", Msg.STATUS, "status", False)
        return _decoded(m.decode_status, fr.payload, "status: STATUS")

    def ping(self, payload: bytes = b"") -> bytes:
        return self._request(Msg.PING, payload, Msg.PONG, "ping", False).payload

    def true_position_um(self) -> float | None:
        return self._last_truth

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.t.close()

    # ------------------------------------------------------------------ streaming
    def stream_blocks(self, blocks: Sequence[np.ndarray], truth: bool) -> list[BlockReplyArrays]:
        assert self.info is not None
        cap = self.info.fifo_capacity
        window = 4 if self.realtime else 2
        inflight: deque[tuple[int, int]] = deque()     # (seq, n)
        level = 0
        out: list[BlockReplyArrays] = []
        i, nb = 0, len(blocks)
        b = blocks[0] if nb else None              # the next block to send (converted once)
        while b is not None or inflight:
            while b is not None and len(inflight) < window and level + len(b) <= cap:
                payload = m.STREAM_HEAD.pack(self._block_id, len(b), StreamFlag.LAST if i == nb - 1 else 0) \
                    + b.astype("<u2").tobytes()
                self._block_id = (self._block_id + 1) & 0xFFFFFFFF
                inflight.append((self._send(Msg.STREAM, payload, "stream"), len(b)))
                level += len(b)
                i += 1
                b = blocks[i] if i < nb else None
            seq, n = inflight[0]
            deadline = time.monotonic() + self.timeout_s + (n / self._rate() if self.realtime else 0.0)
            while True:
                fr = self._next(deadline, "stream")
                if fr.msg_type == Msg.BLOCK and fr.seq == seq:
                    break
                if fr.msg_type == Msg.ERROR and any(fr.seq == s for s, _ in inflight):
                    self._other(fr, fr.seq, "stream", True)
                self._other(fr, -1, "stream", True)
            inflight.popleft()
            level -= n
            try:
                r = m.decode_block(fr.payload, truth)
            except (ValueError, struct.error) as e:
                raise ProtocolError(f"stream: malformed BLOCK: {e}") from e
            if r.flags and len(r.flags) != n:
                raise ProtocolError(f"stream: BLOCK has {len(r.flags)} samples, block sent had {n}")
            tr = None if r.truth is None else np.frombuffer(r.truth, dtype="<f4")
            if tr is not None and len(tr):
                self._last_truth = float(tr[-1])
            out.append(BlockReplyArrays(self._unwrap(r.first_tick, self._tick_ref), r.fifo_level, np.frombuffer(r.adc_codes, dtype="<u2"),
                                        np.frombuffer(r.flags, dtype=np.uint8), tr))
        return out

    def _rate(self) -> float:
        return float(self._wire.sample_rate_hz) if self._wire else 1.0

    # ------------------------------------------------------------------ servo
    def _decode_sample(self, p: bytes, ref: int | None) -> tuple[int, int, int, int, float]:
        try:
            if self._truth:
                t32, adc, applied, flags, truth = _SAMPLE_T(p)
                self._last_truth = truth
            else:
                t32, adc, applied, flags = _SAMPLE(p)
                truth = _NAN
        except struct.error:
            raise ProtocolError(f"servo: malformed SAMPLE ({len(p)} bytes)") from None
        return self._unwrap(t32, ref), adc, applied, flags, truth

    def _unwrap(self, t32: int, ref: int | None) -> int:
        """Wire ticks are u32: extend them to the device's full count around the last one seen."""
        if ref is None:
            tick = t32
        else:
            d = (t32 - ref) & 0xFFFFFFFF
            tick = ref + (d - 0x100000000 if d >= 0x80000000 else d)
        self._tick_ref = tick
        return tick

    def servo_begin(self) -> tuple[int, int, int, int, float]:
        fr = self._request(Msg.SERVO_BEGIN, b"", Msg.SAMPLE, "servo_begin")
        return self._decode_sample(fr.payload, self._tick_ref)

    def servo_out(self, tick: int, code: int) -> tuple[int, int, int, int, float]:
        seq = self._seq
        self._seq = (seq + 1) & 0xFF
        t = self.t
        try:
            t.write(_enc_servo_out(seq, tick & 0xFFFFFFFF, code))
        except BridgeConnectionError as e:
            raise BridgeConnectionError(self._lost_text("servo_step", str(e))) from e
        deadline = time.monotonic() + self.timeout_s
        if not self._frames and self.dec.idle:
            # the usual case: one read brings exactly one whole SAMPLE (fixed size on the wire);
            # anything else goes to the general decoder below, which counts what is wrong
            try:
                data = t.read(self.timeout_s)
            except BridgeConnectionError as e:
                raise BridgeConnectionError(self._lost_text("servo_step", str(e))) from e
            s = self._fast_sample(data, tick)
            if s is not None:
                if self.realtime:
                    return self._newest(s, seq)
                return s
            if data:
                self._frames.extend(self.dec.feed(data))
        while True:
            fr = self._next(deadline, "servo_step")
            if fr.msg_type == Msg.SAMPLE:
                s = self._decode_sample(fr.payload, tick)
                if s[0] > tick:
                    break
                self.stale_replies += 1
                continue
            self._other(fr, seq, "servo_step", True)
        if self.realtime:
            return self._newest(s, seq)
        return s

    def _fast_sample(self, data: bytes, tick: int) -> tuple[int, int, int, int, float] | None:
        """``data`` as the SAMPLE after ``tick`` if it is exactly one good SAMPLE frame, else None."""
        if self._truth:
            if len(data) != _SAMPLE_TRUTH_WIRE:
                return None
            pkt = _cobs_raw(data[:-1]) if data[-1] == 0 else None
            if pkt is None or len(pkt) != _SAMPLE_TRUTH_SIZE or _crc32(pkt) != _RESIDUE:
                return None
            mt, _seq, n, t32, adc, applied, flags, truth, _c = _SAMPLE_T_PACKET(pkt)
            if mt != _T_SAMPLE or n != _N_SAMPLE_T:
                return None
        else:
            if len(data) != _SAMPLE_WIRE:
                return None
            pkt = _cobs_raw(data[:-1]) if data[-1] == 0 else None
            if pkt is None or len(pkt) != _SAMPLE_SIZE or _crc32(pkt) != _RESIDUE:
                return None
            mt, _seq, n, t32, adc, applied, flags, _c = _SAMPLE_PACKET(pkt)
            if mt != _T_SAMPLE or n != _N_SAMPLE:
                return None
            truth = _NAN
        d = (t32 - tick) & 0xFFFFFFFF            # _unwrap around the tick answered
        full = tick + (d - 0x100000000 if d >= 0x80000000 else d)
        if full <= tick:
            return None                          # stale: the general path counts it
        self.dec.counts.good += 1
        self._tick_ref = full
        if self._truth:
            self._last_truth = truth
        return (full, adc, applied, flags, truth)

    def _newest(self, s: tuple[int, int, int, int, float], seq: int) -> tuple[int, int, int, int, float]:
        """Real time: the host fell behind if several samples queued up; answer the newest."""
        data = self.t.read(0.0)
        if data:
            self._frames.extend(self.dec.feed(data))
        while self._frames:
            fr = self._frames.popleft()
            if fr.msg_type == Msg.SAMPLE:
                s = self._decode_sample(fr.payload, s[0])
            else:
                self._other(fr, seq, "servo_step", True)
        return s
