"""The byte face of the emulated bridge: frames in, frames out (the ByteDevice contract).

Servers (pty, TCP, emulated USB) only move bytes through :class:`FramedDevice`; every
message rule of docs/protocol.md is applied here and in ``core.py``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from piezo_hil.protocol import fast
from piezo_hil.protocol import messages as m
from piezo_hil.protocol.framing import FrameDecoder, encode_frame
from piezo_hil.protocol.messages import Err, Fault, Msg

from .core import BlockOut, BridgeFirmware, DeviceError, Sample

_SAMPLE = m.SAMPLE.pack
_SAMPLE_T = m.SAMPLE_TRUTH.pack
_SERVO_OUT = m.SERVO_OUT.unpack
_ACK = m.ACK.pack
_SERVO_OUT_WIRE = fast.SERVO_OUT_WIRE
_dec_servo_out = fast.decode_servo_out
_enc_sample = fast.encode_sample
_enc_sample_t = fast.encode_sample_truth
_REQUESTS = frozenset(int(t) for t in m.REQUEST_SIZES)


class FramedDevice:
    """A :class:`BridgeFirmware` behind COBS/CRC framing. Implements ``ByteDevice``."""

    def __init__(self, core: BridgeFirmware) -> None:
        self.core = core
        self.decoder = FrameDecoder()
        self._tx_seq = 0           # device counter for unsolicited frames
        self._seen_bad = 0
        self._now_s = time.monotonic()  # the now_s of the latest call: poll_interval_s counts from it

    # ---------------------------------------------------------------- ByteDevice
    def receive(self, data: bytes, now_s: float) -> bytes:
        core = self.core
        self._now_s = now_s
        if len(data) == _SERVO_OUT_WIRE and self.decoder.idle:
            so = _dec_servo_out(data)
            if so is not None:
                return self._servo_fast(so, now_s)
        out: list[bytes] = []
        if core.realtime:
            core.advance(now_s)      # ticks that fell due before these bytes arrived
            self._drain(out)
        for fr in self.decoder.feed(data):
            core.touch(now_s)
            try:
                out.append(self._handle(fr.msg_type, fr.seq, fr.payload, now_s))
            except DeviceError as e:
                out.append(self._error(fr.seq, fr.msg_type, e.code, e.detail))
            except Exception:        # a firmware bug must not take the device down: go safe
                core.go_fault(Fault.INTERNAL, fr.msg_type, now_s)
                out.append(self._error(fr.seq, fr.msg_type, Err.FAULTED, int(Fault.INTERNAL)))
        self._sync_bad()
        self._drain(out)
        return b"".join(out)

    def _servo_fast(self, so: tuple[int, int, int], now_s: float) -> bytes:
        """One good SERVO_OUT frame alone (the per-tick case): the same rules as ``_handle``."""
        core = self.core
        seq, tick32, code = so
        out = b""
        if core.realtime:
            core.advance(now_s)      # ticks that fell due before these bytes arrived
            if core.outbox:
                parts: list[bytes] = []
                self._drain(parts)
                out = b"".join(parts)
        self.decoder.counts.good += 1
        core.touch(now_s)
        try:
            smp = core.servo_out(self._unwrap(tick32), code, now_s)
            if smp is not None:
                tick, adc, applied, flags, truth = smp
                if core._truth_on:
                    out += _enc_sample_t(seq, tick & 0xFFFFFFFF, adc, applied, flags, truth)
                else:
                    out += _enc_sample(seq, tick & 0xFFFFFFFF, adc, applied, flags)
        except DeviceError as e:
            out += self._error(seq, Msg.SERVO_OUT, e.code, e.detail)
        except Exception:            # a firmware bug must not take the device down: go safe
            core.go_fault(Fault.INTERNAL, Msg.SERVO_OUT, now_s)
            out += self._error(seq, Msg.SERVO_OUT, Err.FAULTED, int(Fault.INTERNAL))
        if core.outbox:
            parts = [out]
            self._drain(parts)
            out = b"".join(parts)
        return out

    def poll(self, now_s: float) -> bytes:
        self._now_s = now_s
        self.core.advance(now_s)
        out: list[bytes] = []
        self._drain(out)
        return b"".join(out)

    def poll_interval_s(self) -> float:
        """Time until the next poll is due, from the ``now_s`` of the latest call.

        Every server adds this to the ``now_s`` it passed in, so it must count from that time, not
        from the clock read after the call: that scheduled the next poll early by the call's own
        duration (0.1 ms for a servo tick, ms for CONFIGURE), an empty poll whose lateness was
        measured against the wrong time (the emulator's tick-lateness log overstated its stalls).
        """
        return self.core.poll_interval_s(self._now_s)

    def link_lost(self, now_s: float) -> None:
        self._now_s = now_s
        self.core.link_lost(now_s)
        self.core.outbox.clear()     # nobody to tell
        self.decoder.reset()

    # ---------------------------------------------------------------- internals
    def _error(self, seq: int, req_type: int, code: Err, detail: int) -> bytes:
        core = self.core
        core.last_error = code
        core.n["errors_replied"] += 1
        return encode_frame(Msg.ERROR, seq, m.ERROR.pack(int(code), req_type, int(core.state),
                                                         int(core.fault), detail & 0xFFFF))

    def _sync_bad(self) -> None:
        c = self.decoder.counts
        if c.bad != self._seen_bad:
            self._seen_bad = c.bad
            n = self.core.n
            n["crc_errors"] = c.crc
            n["framing_errors"] = c.framing + c.short + c.length
            n["oversize_frames"] = c.oversize
            self.core.last_error = {"crc": Err.CRC, "oversize": Err.OVERSIZE}.get(
                self.decoder.last_error, Err.FRAMING)

    def _drain(self, out: list[bytes]) -> None:
        box = self.core.outbox
        if not box:
            return
        for kind, seq, content in box:
            if seq is None:
                seq = self._tx_seq
                self._tx_seq = (self._tx_seq + 1) & 0xFF
            if kind == Msg.SAMPLE:
                out.append(encode_frame(Msg.SAMPLE, seq, self._sample(content)))
            elif kind == Msg.BLOCK:
                out.append(encode_frame(Msg.BLOCK, seq, self._block(content)))
            elif kind == Msg.FAULT:
                fault, tick, detail = content
                out.append(encode_frame(Msg.FAULT, seq, m.FAULT.pack(
                    fault, int(self.core.state), tick & 0xFFFFFFFF, detail)))
        box.clear()

    def _sample(self, s: Sample) -> bytes:
        tick, adc, applied, flags, truth = s
        if self.core._truth_on:
            return _SAMPLE_T(tick & 0xFFFFFFFF, adc, applied, flags, truth)
        return _SAMPLE(tick & 0xFFFFFFFF, adc, applied, flags)

    def _block(self, b: BlockOut) -> bytes:
        return m.encode_block(b.block_id, b.first_tick, b.fifo_level, b.flags_or,
                              b.adc.astype("<u2").tobytes(), b.flags.tobytes(),
                              None if b.truth is None else b.truth.astype("<f4").tobytes())

    def _handle(self, t: int, seq: int, p: bytes, now: float) -> bytes:
        core = self.core
        if t not in _REQUESTS:
            raise DeviceError(Err.UNKNOWN_TYPE, t, f"unknown message type 0x{t:02x}")
        size = m.REQUEST_SIZES[t]
        if size is not None and len(p) != size:
            raise DeviceError(Err.LENGTH, size, f"{Msg(t).name} payload must be {size} bytes")
        if t == Msg.SERVO_OUT:                      # the hot path first
            tick, code = _SERVO_OUT(p)
            s = core.servo_out(self._unwrap(tick), code, now)
            return b"" if s is None else encode_frame(Msg.SAMPLE, seq, self._sample(s))
        if t == Msg.STREAM:
            if len(p) < m.STREAM_HEAD.size:
                raise DeviceError(Err.LENGTH, m.STREAM_HEAD.size, "STREAM shorter than its header")
            block_id, n, flags = m.STREAM_HEAD.unpack_from(p, 0)
            if len(p) != m.STREAM_HEAD.size + 2 * n:
                raise DeviceError(Err.LENGTH, n, f"STREAM says {n} samples, carries {len(p)} bytes")
            codes = np.frombuffer(p, dtype="<u2", count=n, offset=m.STREAM_HEAD.size).astype(np.int64)
            b = core.stream(seq, block_id, codes, flags, now)
            return b"" if b is None else encode_frame(Msg.BLOCK, seq, self._block(b))
        if t == Msg.HELLO:
            (ver,) = m.HELLO.unpack(p)
            return encode_frame(Msg.HELLO_ACK, seq, m.encode_device_info(core.hello(ver, now)))
        if t == Msg.CONFIGURE:
            c = core.configure(m.decode_config(p), now)
            return encode_frame(Msg.CONFIG_ACK, seq, m.encode_config(c))
        if t == Msg.SERVO_BEGIN:
            s = core.servo_begin(now)
            return encode_frame(Msg.SAMPLE, seq, self._sample(s))
        if t == Msg.STATUS_REQ:
            return encode_frame(Msg.STATUS, seq, m.encode_status(core.status()))
        if t == Msg.PING:
            return encode_frame(Msg.PONG, seq, p)
        fn: Any = {Msg.ARM: core.arm, Msg.DISARM: core.disarm, Msg.SERVO_END: core.servo_end,
                   Msg.CLEAR_FAULT: core.clear_fault}[Msg(t)]
        state = fn(now)
        return encode_frame(Msg.ACK, seq, _ACK(t, int(state)))

    def _unwrap(self, tick32: int) -> int:
        """Wire ticks are u32; extend to the device's full count around the latest sample."""
        ref = self.core._servo_tick
        if ref < 0:
            return tick32
        d = (tick32 - ref) & 0xFFFFFFFF
        if d >= 0x80000000:
            d -= 0x100000000
        return ref + d

