"""The bridge firmware's state machine (docs/protocol.md §4–§8), above the byte layer.

Commands are methods; each validates the lifecycle, enforces the safety limits and drives
the twin. Errors are raised as :class:`DeviceError` carrying the protocol's error code, so
the framed device (``device.py``) and the in-process host link answer them identically.

Safety lives here, not on the host: every output passes the clamp to [u_min, u_max] and the
slew limiter before it reaches the DAC; a watchdog, a deadline counter and link loss all end
in the same linear ramp to the safe code within ``safe_ramp_us``.

Time: in lockstep (virtual time) the twin advances one sample per output the host sends;
in real-time mode :meth:`advance` ticks it from the wall clock and answers arrive late or
not at all. The watchdog always runs on the wall clock (``now_s``), in both modes.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from piezo_hil.protocol.framing import PROTOCOL_VERSION
from piezo_hil.protocol.messages import (
    SLEW_UNLIMITED,
    Cap,
    ConfigFlag,
    DeviceInfo,
    Err,
    Fault,
    Msg,
    SampleFlag,
    State,
    Status,
    StreamFlag,
    WireConfig,
)

FIRMWARE_VERSION = 0x0100

_CLAMPED = int(SampleFlag.CLAMPED)
_SLEW = int(SampleFlag.SLEW_LIMITED)
_SAT = int(SampleFlag.SATURATED)
_MISSED = int(SampleFlag.MISSED)
_UNDERRUN = int(SampleFlag.UNDERRUN)
_ARMED_STATES = (State.ARMED, State.STREAMING, State.SERVO)
_S_SERVO = int(State.SERVO)
_NAN = math.nan
_F32 = struct.Struct("<f")


def _f32_round(x: float) -> float:
    """Round to float32, as the wire carries it (so every backend reports the same truth)."""
    return _F32.unpack(_F32.pack(x))[0]


class DeviceError(Exception):
    """A command the firmware refuses; becomes an ERROR frame (§8.1)."""

    def __init__(self, code: Err, detail: int = 0, message: str = "") -> None:
        super().__init__(message or code.name)
        self.code = code
        self.detail = detail


@dataclass(frozen=True)
class BoardSpec:
    """What the bridge board is: converters, calibration, limits of the hardware."""

    vendor: str
    model: str
    serial: str
    dac_bits: int
    dac_v0: float            # V at code 0
    dac_v_per_code: float
    adc_bits: int
    adc_v0: float
    adc_v_per_code: float
    sensor_um0: float        # µm at sensor 0 V
    sensor_um_per_v: float
    max_rate_hz: int
    min_rate_hz: int = 1000
    fifo_capacity: int = 4096
    max_block: int = 512
    power_on_code: int | None = None   # DAC code at power-on (default: the code nearest 0 V)

    def code_of_v(self, v: float) -> int:
        c = round((v - self.dac_v0) / self.dac_v_per_code)
        return min(max(c, 0), (1 << self.dac_bits) - 1)


# One servo sample: (tick, ADC code, DAC code applied at that tick, flags, truth µm or nan).
# A plain tuple: it is built once per tick.
Sample = tuple[int, int, int, int, float]


@dataclass
class BlockOut:
    """Sensor samples of one played STREAM block."""

    seq: int
    block_id: int
    first_tick: int
    fifo_level: int
    flags_or: int
    adc: np.ndarray          # uint16
    flags: np.ndarray        # uint8
    truth: np.ndarray | None  # float32 µm


@dataclass
class _Queued:
    seq: int
    block_id: int
    codes: np.ndarray        # int64 requested codes
    last: bool
    pos: int = 0
    first_tick: int = -1
    adc: list[np.ndarray] = field(default_factory=list)
    flags: list[np.ndarray] = field(default_factory=list)
    truth: list[np.ndarray] = field(default_factory=list)


# Outbound asynchronous messages: (Msg type, seq or None for "device counter", content).
Outgoing = tuple[Msg, "int | None", Any]


class BridgeFirmware:
    """The emulated bridge: one instance per device, driving one twin."""

    def __init__(self, board: BoardSpec, twin_factory: Callable[[int], Any], *,
                 realtime: bool = False, truth: bool = True) -> None:
        self.board = board
        self._twin_factory = twin_factory      # sample_rate_hz -> Twin
        self.twin: Any = None
        self._twin_rate = 0
        self.realtime = realtime
        caps = (Cap.TRUTH if truth else 0) | (Cap.REALTIME if realtime else Cap.LOCKSTEP)
        self.info = DeviceInfo(
            PROTOCOL_VERSION, FIRMWARE_VERSION, board.vendor[:16], board.model[:16], board.serial[:16],
            board.dac_bits, board.adc_bits, board.fifo_capacity, board.max_block, board.min_rate_hz,
            board.max_rate_hz,
            int(caps), board.dac_v0, board.dac_v_per_code, board.adc_v0, board.adc_v_per_code,
            board.sensor_um0, board.sensor_um_per_v)
        self.dac_max = (1 << board.dac_bits) - 1
        self.adc_max = (1 << board.adc_bits) - 1
        pon = board.power_on_code if board.power_on_code is not None else board.code_of_v(0.0)
        self.state = State.IDLE
        self.fault = Fault.NONE
        self.cfg: WireConfig | None = None
        self.handshaken = False
        self.code = pon                  # DAC code applied now
        self._pos_q16 = pon << 16        # slew limiter position (Q16.16 codes)
        self.tick = 0                    # samples since power-on
        self.last_rx_s = -math.inf
        self.last_error = Err.OK
        # counters (STATUS)
        self.n = dict(rx_frames=0, crc_errors=0, framing_errors=0, oversize_frames=0, errors_replied=0,
                      clamped=0, slew_limited=0, saturated=0, underruns=0, deadline_misses=0,
                      late_outputs=0)
        # limits, decoded from cfg
        self._lo = 0
        self._hi = self.dac_max
        self._slew = SLEW_UNLIMITED
        self._truth_on = False
        self._dt_s = 0.0
        # servo
        self._servo_tick = -1            # tick of the last sample sent in servo mode
        self._pending: int | None = None  # real-time: output received for the next tick
        self._consec_miss = 0
        # real-time engine
        self._fifo: deque[_Queued] = deque()
        self._fifo_level = 0
        self._underrun_open = False
        self._ramp: deque[int] = deque()  # codes of the safety ramp still to play
        self._rt_next_s = math.inf       # wall time of the next tick (real-time)
        self.outbox: list[Outgoing] = []
        # a short log of safety events, for tests and the STATUS reader: (tick, what, detail)
        self.safety_log: deque[tuple[int, str, int]] = deque(maxlen=64)

    # ------------------------------------------------------------------ helpers
    def _need(self, ok: bool, code: Err = Err.LIFECYCLE, message: str = "") -> None:
        if not ok:
            raise DeviceError(code, message=message)

    def _guard(self, now_s: float, *allowed: State) -> None:
        """Feed the watchdog check, then refuse the command unless the state allows it."""
        self.check_watchdog(now_s)
        if not self.handshaken:
            raise DeviceError(Err.NOT_HANDSHAKEN, message="HELLO first")
        if self.state not in allowed:
            if self.state == State.FAULT:
                raise DeviceError(Err.FAULTED, int(self.fault), f"device in FAULT {self.fault.name}")
            raise DeviceError(Err.LIFECYCLE, int(self.state), f"not allowed in state {self.state.name}")

    def touch(self, now_s: float) -> None:
        """A valid frame arrived: the watchdog is fed (after checking it had not expired)."""
        self.check_watchdog(now_s)
        self.last_rx_s = now_s
        self.n["rx_frames"] += 1

    def check_watchdog(self, now_s: float) -> None:
        cfg = self.cfg
        if (cfg is not None and self.state in _ARMED_STATES
                and now_s - self.last_rx_s > cfg.watchdog_us * 1e-6):
            self.go_fault(Fault.WATCHDOG, int((now_s - self.last_rx_s) * 1e3), now_s)

    # ------------------------------------------------------------------ commands
    def hello(self, host_version: int, now_s: float) -> DeviceInfo:
        self.check_watchdog(now_s)
        if host_version >> 8 != PROTOCOL_VERSION >> 8:
            raise DeviceError(Err.VERSION, PROTOCOL_VERSION,
                              f"host protocol {host_version >> 8}.x, device speaks {PROTOCOL_VERSION >> 8}.x")
        self.handshaken = True
        return self.info

    def configure(self, c: WireConfig, now_s: float) -> WireConfig:
        self._guard(now_s, State.IDLE, State.CONFIGURED)
        b = self.board
        checks = (
            b.min_rate_hz <= c.sample_rate_hz <= b.max_rate_hz,
            c.u_min_code <= self.dac_max,
            c.u_min_code <= c.u_max_code <= self.dac_max,
            c.slew_q16 >= 1,
            1000 <= c.watchdog_us <= 60_000_000,
            c.u_min_code <= c.safe_code <= c.u_max_code,
            1 <= c.safe_ramp_us <= 10_000_000,
            1 <= c.max_deadline_misses,
            c.flags & ~int(ConfigFlag.REPORT_TRUTH) == 0
            and (not c.flags & ConfigFlag.REPORT_TRUTH or bool(self.info.capabilities & Cap.TRUTH)),
        )
        for i, ok in enumerate(checks):
            if not ok:
                raise DeviceError(Err.CONFIG, i, f"CONFIGURE field {WireConfig.FIELDS[i]} out of range")
        self.cfg = c
        self._lo, self._hi, self._slew = c.u_min_code, c.u_max_code, c.slew_q16
        self._truth_on = bool(c.flags & ConfigFlag.REPORT_TRUTH)
        self._dt_s = 1.0 / c.sample_rate_hz
        if self.twin is None or self._twin_rate != c.sample_rate_hz:
            self._new_twin(c.sample_rate_hz)
        self.state = State.CONFIGURED
        # a configured, disarmed device holds the safe code
        self._start_ramp(c.safe_code, "configure")
        self._ramp_go(now_s)
        return c

    def _new_twin(self, rate_hz: int) -> None:
        self.twin = self._twin_factory(rate_hz)
        self._twin_rate = rate_hz

    def arm(self, now_s: float) -> State:
        self.check_watchdog(now_s)
        if self.handshaken and self.state == State.IDLE:
            raise DeviceError(Err.NOT_CONFIGURED, message="ARM before CONFIGURE")
        self._guard(now_s, State.CONFIGURED)
        self.state = State.ARMED
        self.last_rx_s = max(self.last_rx_s, now_s)
        self._ramp.clear()     # an unfinished ramp stops: the host takes over from here (§8.3)
        self._consec_miss = 0
        self._underrun_open = False
        if self.realtime:
            self._rt_start(now_s)
        return self.state

    def disarm(self, now_s: float) -> State:
        """Always accepted once handshaken (a safety command): ramp to safe, then CONFIGURED."""
        self.check_watchdog(now_s)
        self._need(self.handshaken, Err.NOT_HANDSHAKEN, "HELLO first")
        if self.state in _ARMED_STATES:
            self._drop_fifo()
            self.state = State.CONFIGURED
            assert self.cfg is not None
            self._start_ramp(self.cfg.safe_code, "disarm")
            self._ramp_go(now_s)
        return self.state

    def clear_fault(self, now_s: float) -> State:
        self.check_watchdog(now_s)
        self._need(self.handshaken, Err.NOT_HANDSHAKEN, "HELLO first")
        if self.state == State.FAULT:
            self.fault = Fault.NONE
            self._consec_miss = 0
            self.state = State.CONFIGURED if self.cfg is not None else State.IDLE
        return self.state

    def status(self) -> Status:
        n = self.n
        return Status(int(self.state), int(self.fault), int(self.last_error), self._fifo_level,
                      self.tick & 0xFFFFFFFF, self.code, n["rx_frames"], n["crc_errors"],
                      n["framing_errors"], n["oversize_frames"], n["errors_replied"], n["clamped"],
                      n["slew_limited"], n["saturated"], n["underruns"], n["deadline_misses"],
                      n["late_outputs"])

    # -------------------------------------------------------------- safety core
    def limit_block(self, req: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clamp then slew-limit a block of requested codes (int64): -> (applied codes, flags) (§6)."""
        clamped = np.clip(req, self._lo, self._hi)
        flags = np.where(clamped != req, _CLAMPED, 0).astype(np.uint8)
        s = self._slew
        if s == SLEW_UNLIMITED:
            applied = clamped
            self._pos_q16 = int(applied[-1]) << 16
        else:
            steps = np.diff(clamped, prepend=self.code)
            if self._pos_q16 == self.code << 16 and int(np.abs(steps).max()) << 16 <= s:
                applied = clamped
                self._pos_q16 = int(applied[-1]) << 16
            else:
                applied = np.empty_like(clamped)
                pos = self._pos_q16
                for k, c in enumerate(clamped.tolist()):
                    t = c << 16
                    if abs(t - pos) > s:
                        pos = pos + s if t > pos else pos - s
                        flags[k] |= _SLEW
                    else:
                        pos = t
                    applied[k] = (pos + 0x8000) >> 16
                self._pos_q16 = pos
        self.code = int(applied[-1])
        return applied, flags

    def _start_ramp(self, target: int, why: str) -> None:
        """Linear ramp from the applied code to ``target`` within safe_ramp_us (§8.3)."""
        assert self.cfg is not None
        n = max(1, math.ceil(self.cfg.safe_ramp_us * 1e-6 * self.cfg.sample_rate_hz))
        start = self.code
        self._ramp.clear()
        if start != target:
            self._ramp.extend(int(round(start + (target - start) * (k + 1) / n)) for k in range(n))
        self.safety_log.append((self.tick, f"ramp:{why}", target))

    def _ramp_go(self, now_s: float) -> None:
        """Lockstep: play the ramp now. Real-time: make sure the clock runs to play it."""
        if not self.realtime:
            self._play_ramp_now()
        elif self._rt_next_s == math.inf:
            self._rt_next_s = now_s + self._dt_s

    def _play_ramp_now(self) -> None:
        """Lockstep: the ramp plays at once, in virtual time."""
        if self._ramp:
            codes = np.fromiter(self._ramp, dtype=np.int64, count=len(self._ramp))
            self._ramp.clear()
            self._run_raw(codes)
            self.safety_log.append((self.tick, "ramp:done", self.code))

    def _run_raw(self, codes: np.ndarray) -> Any:
        """Apply codes that are already safe (ramps): bypass the limiter, keep it in sync."""
        blk = self.twin.run_block(codes)
        self.tick += len(codes)
        self.code = int(codes[-1])
        self._pos_q16 = self.code << 16
        return blk

    def go_fault(self, fault: Fault, detail: int, now_s: float) -> None:
        if self.state == State.FAULT:
            return
        self._drop_fifo()
        self.state = State.FAULT
        self.fault = fault
        self.outbox.append((Msg.FAULT, None, (int(fault), self.tick, detail & 0xFFFF)))
        if self.cfg is not None and self.twin is not None:
            self._start_ramp(self.cfg.safe_code, f"fault:{fault.name}")
            self._ramp_go(now_s)
        self.safety_log.append((self.tick, f"fault:{fault.name}", detail))

    def link_lost(self, now_s: float) -> None:
        """The transport saw the host go: armed → fault LINK_LOST and ramp to safe."""
        if self.state in _ARMED_STATES:
            self.go_fault(Fault.LINK_LOST, 0, now_s)
        self.handshaken = False

    def _drop_fifo(self) -> None:
        self._fifo.clear()
        self._fifo_level = 0
        self._pending = None
        self._servo_tick = -1

    # ------------------------------------------------------------------ stream
    def stream(self, seq: int, block_id: int, req: np.ndarray, flags: int, now_s: float) -> BlockOut | None:
        """Play one block of requested DAC codes. Lockstep: at once, returns its BLOCK.

        Real-time: queued in the FIFO; its BLOCK goes to the outbox when it has played.
        """
        self._guard(now_s, State.ARMED, State.STREAMING)
        n = len(req)
        if n == 0 or n > self.board.max_block:
            raise DeviceError(Err.BLOCK_TOO_LONG, self.board.max_block,
                              f"block of {n} samples; 1..{self.board.max_block} allowed")
        last = bool(flags & StreamFlag.LAST)
        if not self.realtime:
            first = self.tick
            applied, fl = self.limit_block(req)
            blk = self.twin.run_block(applied)
            self.tick += n
            return self._block_out(seq, block_id, first, 0, applied, fl, blk)
        free = self.board.fifo_capacity - self._fifo_level
        if n > free:
            raise DeviceError(Err.FIFO_OVERFLOW, free, f"block of {n} samples, FIFO has {free} free")
        self._fifo.append(_Queued(seq, block_id, req, last))
        self._fifo_level += n
        self.state = State.STREAMING
        return None

    def _block_out(self, seq: int, block_id: int, first: int, fifo: int, applied: np.ndarray,
                   fl: np.ndarray, blk: Any) -> BlockOut:
        sat = np.asarray(blk.saturated, dtype=bool)
        if sat.any():
            fl |= np.where(sat, _SAT, 0).astype(np.uint8)
            self.n["saturated"] += int(sat.sum())
        self._count_flags(fl)
        adc = np.asarray(blk.adc_codes).astype(np.uint16)
        truth = np.asarray(blk.true_um, dtype=np.float32) if self._truth_on else None
        return BlockOut(seq, block_id, first, fifo, int(np.bitwise_or.reduce(fl)), adc, fl, truth)

    def _count_flags(self, fl: np.ndarray) -> None:
        if fl.any():
            self.n["clamped"] += int(np.count_nonzero(fl & _CLAMPED))
            self.n["slew_limited"] += int(np.count_nonzero(fl & _SLEW))

    # ------------------------------------------------------------------- servo
    def servo_begin(self, now_s: float) -> Sample:
        """Enter servo mode: the device takes sample 0 of the session now and reports it."""
        self._guard(now_s, State.ARMED)
        self.state = State.SERVO
        self._consec_miss = 0
        self._pending = None
        s = self._servo_sample(self.code, 0)
        if self.realtime:
            self._rt_next_s = now_s + self._dt_s
        return s

    def servo_out(self, tick: int, req: int, now_s: float) -> Sample | None:
        """The host's answer to sample ``tick``: the output for the next tick.

        Lockstep: applied at once, returns the next sample. Real-time: stored until the
        next tick (late answers are counted and dropped); returns None.
        This is the per-tick path: module constants, no enum lookups, a plain tuple back.
        """
        if self.state != _S_SERVO:
            self._guard(now_s, State.SERVO)
        if tick != self._servo_tick:
            if self.realtime and tick < self._servo_tick:
                self.n["late_outputs"] += 1
                return None
            raise DeviceError(Err.STALE_TICK, self._servo_tick & 0xFFFF,
                              f"SERVO_OUT for tick {tick}, latest sample is {self._servo_tick}")
        if self.realtime:
            self._pending = req
            return None
        return self._servo_sample(req, 0)

    def _wd_s(self) -> float:
        return self.cfg.watchdog_us * 1e-6 if self.cfg is not None else math.inf

    def _servo_sample(self, req: int, extra: int) -> Sample:
        # clamp then slew (limit_one, inlined for the per-tick path)
        flags = extra
        if req < self._lo:
            req = self._lo
            flags |= _CLAMPED
            self.n["clamped"] += 1
        elif req > self._hi:
            req = self._hi
            flags |= _CLAMPED
            self.n["clamped"] += 1
        s = self._slew
        target = req << 16
        if s != SLEW_UNLIMITED and abs(target - self._pos_q16) > s:
            pos = self._pos_q16 + s if target > self._pos_q16 else self._pos_q16 - s
            flags |= _SLEW
            self.n["slew_limited"] += 1
            self._pos_q16 = pos
            code = (pos + 0x8000) >> 16
        else:
            self._pos_q16 = target
            code = req
        self.code = code
        adc, sat = self.twin.step(code)
        if sat:
            flags |= _SAT
            self.n["saturated"] += 1
        t = self.tick
        self.tick = t + 1
        self._servo_tick = t
        if self._truth_on:
            return (t, adc, code, flags, _f32_round(self.twin.true_position_um))  # type: ignore[return-value]
        return (t, adc, code, flags, _NAN)  # type: ignore[return-value]

    def servo_end(self, now_s: float) -> State:
        self._guard(now_s, State.SERVO)
        self.state = State.ARMED
        self._pending = None
        self._servo_tick = -1
        return self.state

    # ---------------------------------------------------------- real-time engine
    def _rt_start(self, now_s: float) -> None:
        self._rt_next_s = now_s + self._dt_s

    def poll_interval_s(self, now_s: float) -> float:
        """How long until something must happen without input (watchdog or a tick)."""
        wd = math.inf
        if self.cfg is not None and self.state in _ARMED_STATES:
            wd = max(0.0, self.last_rx_s + self._wd_s() - now_s) + 1e-4
        if not self.realtime or self._rt_next_s == math.inf:
            return wd
        if self.state == State.SERVO:
            return min(wd, max(0.0, self._rt_next_s - now_s))
        return min(wd, max(0.0, self._rt_next_s - now_s, 5e-4))

    def advance(self, now_s: float) -> None:
        """Real-time: run every tick due by ``now_s``; always: check the watchdog."""
        self.check_watchdog(now_s)
        if not self.realtime:
            return
        while self._rt_next_s <= now_s:
            due = int((now_s - self._rt_next_s) / self._dt_s) + 1
            if self.state == State.SERVO:
                self._rt_servo_tick()
                self._rt_next_s += self._dt_s
                continue
            ran = self._rt_run(due)
            self._rt_next_s += ran * self._dt_s
            if self._rt_next_s == math.inf:
                break

    def _rt_servo_tick(self) -> None:
        extra = 0
        if self._pending is not None:
            req = self._pending
            self._pending = None
            self._consec_miss = 0
        else:
            req = self.code
            extra = _MISSED
            self._consec_miss += 1
            self.n["deadline_misses"] += 1
        s = self._servo_sample(req, extra)
        self.outbox.append((Msg.SAMPLE, None, s))
        assert self.cfg is not None
        if self._consec_miss >= self.cfg.max_deadline_misses:
            self.go_fault(Fault.DEADLINE, self._consec_miss, self._rt_next_s)

    def _rt_run(self, due: int) -> int:
        """Run up to ``due`` ticks of ramp, FIFO or hold; returns how many ran (≥1 unless frozen)."""
        if self._ramp:
            k = min(due, len(self._ramp))
            codes = np.fromiter((self._ramp.popleft() for _ in range(k)), dtype=np.int64, count=k)
            self._run_raw(codes)
            if not self._ramp:
                self.safety_log.append((self.tick, "ramp:done", self.code))
            return k
        if self.state == State.STREAMING:
            if not self._fifo:
                if not self._underrun_open:
                    self._underrun_open = True
                    self.n["underruns"] += 1
                self._hold(due)
                return due
            q = self._fifo[0]
            k = min(due, len(q.codes) - q.pos)
            req = q.codes[q.pos:q.pos + k]
            if q.pos == 0:
                q.first_tick = self.tick
            applied, fl = self.limit_block(req)
            if self._underrun_open and q.pos == 0:
                fl[0] |= _UNDERRUN
                self._underrun_open = False
            blk = self.twin.run_block(applied)
            self.tick += k
            q.pos += k
            self._fifo_level -= k
            sat = np.asarray(blk.saturated, dtype=bool)
            q.adc.append(np.asarray(blk.adc_codes))
            q.flags.append(fl | np.where(sat, _SAT, 0).astype(np.uint8))
            q.truth.append(np.asarray(blk.true_um))
            if q.pos == len(q.codes):
                self._fifo.popleft()
                fl_all = np.concatenate(q.flags)
                out = BlockOut(q.seq, q.block_id, q.first_tick, self._fifo_level, 0,
                               np.concatenate(q.adc).astype(np.uint16), fl_all,
                               np.concatenate(q.truth).astype(np.float32) if self._truth_on else None)
                nsat = int(np.count_nonzero(fl_all & _SAT))
                self.n["saturated"] += nsat
                self._count_flags(fl_all)
                out.flags_or = int(np.bitwise_or.reduce(fl_all))
                self.outbox.append((Msg.BLOCK, q.seq, out))
                if q.last and not self._fifo:
                    self.state = State.ARMED
            return k
        if self.state in (State.ARMED, State.SERVO):
            self._hold(due)
            return due
        # disarmed or faulted and the ramp is done: the emulator freezes its clock (§4.3)
        self._rt_next_s = math.inf
        return 0

    def _hold(self, n: int) -> None:
        codes = np.full(n, self.code, dtype=np.int64)
        self.twin.run_block(codes)
        self.tick += n
