"""The Bridge: one interface to the stage bridge, whatever carries the bytes.

Lifecycle (docs/protocol.md §4): open → configure → arm → run (stream / servo) → disarm → close.
A call out of that order raises :class:`LifecycleError` before anything is sent; the device
enforces the same order itself. Volts and micrometres here; raw codes only on the link.

A backend supplies a *link* (:class:`Link`): message-level calls to one device. The
in-process ``twin://`` link calls the firmware state machine directly; the framed link
encodes frames over any byte :class:`Transport`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Iterator, NamedTuple, Protocol, Sequence

import numpy as np

from piezo_hil.errors import (
    BridgeConnectionError,
    BridgeError,
    ConfigError,
    DataError,
    FaultError,
    LifecycleError,
    ProtocolError,
)
from piezo_hil.protocol.messages import (
    SLEW_UNLIMITED,
    Cap,
    ConfigFlag,
    DeviceInfo,
    Err,
    Fault,
    SampleFlag,
    Status,
    WireConfig,
)


# ---------------------------------------------------------------------------- data
@dataclass(frozen=True)
class BridgeConfig:
    """What the host asks of the bridge, in physical units (validated once, in configure)."""

    sample_rate_hz: int = 50_000
    u_min_v: float = -2.0
    u_max_v: float = 10.0
    slew_v_per_s: float = math.inf       # inf: no slew limit
    watchdog_s: float = 1.0              # armed with no frame this long → fault WATCHDOG
    safe_v: float = 0.0
    safe_ramp_s: float = 0.05            # fault/disarm ramp reaches safe_v within this
    max_deadline_misses: int = 10        # consecutive servo misses → fault DEADLINE
    report_truth: bool = True            # twin only: report the true position too

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class BridgeInfo:
    """The handshake, in physical units."""

    url: str
    protocol_version: str
    firmware_version: str
    vendor: str
    model: str
    serial: str
    dac_bits: int
    adc_bits: int
    u_range_v: tuple[float, float]       # DAC codes 0 and max, in V
    y_range_um: tuple[float, float]      # ADC codes 0 and max, in µm
    u_lsb_v: float
    y_lsb_um: float
    min_rate_hz: int
    max_rate_hz: int
    fifo_capacity: int
    max_block: int
    has_truth: bool
    realtime: bool
    raw: DeviceInfo = field(repr=False, compare=False)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("raw")
        return d


def info_from_device(url: str, d: DeviceInfo) -> BridgeInfo:
    um_per_code = d.adc_v_per_code * d.sensor_um_per_v
    um0 = d.sensor_um0 + d.adc_v0 * d.sensor_um_per_v
    return BridgeInfo(
        url=url,
        protocol_version=f"{d.protocol_version >> 8}.{d.protocol_version & 0xFF}",
        firmware_version=f"{d.firmware_version >> 8}.{d.firmware_version & 0xFF}",
        vendor=d.vendor, model=d.model, serial=d.serial, dac_bits=d.dac_bits, adc_bits=d.adc_bits,
        u_range_v=(d.dac_v0, d.dac_v0 + d.dac_max_code * d.dac_v_per_code),
        y_range_um=(um0, um0 + d.adc_max_code * um_per_code),
        u_lsb_v=d.dac_v_per_code, y_lsb_um=um_per_code, min_rate_hz=d.min_rate_hz, max_rate_hz=d.max_rate_hz,
        fifo_capacity=d.fifo_capacity, max_block=d.max_block,
        has_truth=bool(d.capabilities & Cap.TRUTH), realtime=bool(d.capabilities & Cap.REALTIME),
        raw=d)


class ServoSample(NamedTuple):
    """One closed-loop tick."""

    tick: int              # device sample index
    y_um: float            # measured displacement
    u_applied_v: float     # output the DAC applied at this tick (after clamp/slew)
    flags: int             # SampleFlag bits
    true_um: float | None  # twin only


@dataclass
class StreamResult:
    """Sensor samples of one open-loop stream, one per output sample."""

    y_um: np.ndarray
    flags: np.ndarray          # uint8 SampleFlag bits per sample
    adc_codes: np.ndarray      # uint16 raw codes (bit-identical across backends)
    first_tick: int
    true_um: np.ndarray | None
    fifo_levels: list[int]

    @property
    def flags_or(self) -> int:
        return int(np.bitwise_or.reduce(self.flags)) if len(self.flags) else 0

    def count(self, flag: SampleFlag) -> int:
        return int(np.count_nonzero(self.flags & int(flag)))


class BlockReplyArrays(NamedTuple):
    first_tick: int
    fifo_level: int
    adc: np.ndarray            # uint16
    flags: np.ndarray          # uint8
    truth: np.ndarray | None   # float32


class Link(Protocol):
    """Message-level access to one bridge device (what a backend provides)."""

    def hello(self) -> DeviceInfo: ...
    def configure(self, c: WireConfig) -> WireConfig: ...
    def arm(self) -> int: ...
    def disarm(self) -> int: ...
    def clear_fault(self) -> int: ...
    def status(self) -> Status: ...
    def stream_blocks(self, blocks: Sequence[np.ndarray], truth: bool) -> list[BlockReplyArrays]: ...
    def servo_begin(self) -> tuple[int, int, int, int, float]: ...
    def servo_out(self, tick: int, code: int) -> tuple[int, int, int, int, float]: ...
    def servo_end(self) -> int: ...
    def true_position_um(self) -> float | None: ...
    def close(self) -> None: ...


# ---------------------------------------------------------------------- error map
_LIFECYCLE_ERRS = {Err.LIFECYCLE, Err.NOT_CONFIGURED, Err.NOT_HANDSHAKEN, Err.STALE_TICK}


def device_error(code: int, request: str, state: int, fault: int, detail: int, what: str = "") -> BridgeError | ConfigError:
    """Map an ERROR reply (or an in-process DeviceError) to the host's typed exception."""
    try:
        err = Err(code)
    except ValueError:
        return ProtocolError(f"{request}: bridge answered unknown error code {code}")
    text = f"{request} refused by the bridge: {err.name}" + (f" ({what})" if what else "")
    if err == Err.FAULTED:
        return fault_error(fault, f"{request} refused: the bridge is in FAULT")
    if err == Err.CONFIG:
        name = WireConfig.FIELDS[detail] if detail < len(WireConfig.FIELDS) else f"field {detail}"
        return ConfigError(f"bridge rejected configuration field {name!r}" + (f": {what}" if what else ""))
    if err in _LIFECYCLE_ERRS:
        return LifecycleError(text)
    return ProtocolError(text + f" [detail {detail}]")


_FAULT_TEXT = {
    Fault.WATCHDOG: "watchdog expired (no frame from the host within watchdog_s)",
    Fault.DEADLINE: "too many consecutive servo deadline misses (max_deadline_misses)",
    Fault.LINK_LOST: "the link to the host was lost",
    Fault.INTERNAL: "internal firmware error",
}


def fault_error(fault: int, context: str) -> FaultError:
    try:
        f = Fault(fault)
    except ValueError:
        return FaultError(f"{context}: unknown fault code {fault}", code=fault, name="UNKNOWN")
    why = _FAULT_TEXT.get(f, f.name)
    return FaultError(f"{context}: {why}; output ramped to the safe voltage. "
                      "Call clear_fault() and configure/arm again.", code=int(f), name=f.name)


class _CodeBlocks:
    """A stream's DAC codes, cut into protocol blocks and converted only when the link sends each.

    Converting block by block means the first frame leaves at once however long the stream
    is (the watchdog is fed from the start), and memory stays one block of codes.
    """

    def __init__(self, u_v: np.ndarray, max_block: int, v0: float, inv_lsb: float, cmax: int) -> None:
        self._u, self._mb, self._v0, self._inv, self._cmax = u_v, max_block, v0, inv_lsb, cmax

    def __len__(self) -> int:
        return -(-len(self._u) // self._mb)

    def __getitem__(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self):
            raise IndexError(i)
        chunk = self._u[i * self._mb:(i + 1) * self._mb]
        return np.clip(np.rint((chunk - self._v0) * self._inv), 0, self._cmax).astype(np.int64)

    def __iter__(self) -> Iterator[np.ndarray]:
        return (self[i] for i in range(len(self)))


_new_tuple = tuple.__new__    # builds a NamedTuple without its Python-level __new__ (per-tick path)

# ---------------------------------------------------------------------- the bridge
_OPEN, _CONFIGURED, _ARMED, _SERVO, _CLOSED = "open", "configured", "armed", "servo", "closed"


class Bridge:
    """The host's handle on one bridge. Use :func:`piezo_hil.hal.open_bridge` to get one."""

    def __init__(self, link: Link, url: str) -> None:
        self._link = link
        self._url = url
        self._phase = _OPEN
        self._cfg: BridgeConfig | None = None
        self._wire: WireConfig | None = None
        try:
            self._info = info_from_device(url, link.hello())
        except BaseException:
            link.close()
            raise
        d = self._info.raw
        self._v0, self._vlsb, self._cmax = d.dac_v0, d.dac_v_per_code, d.dac_max_code
        self._inv_vlsb = 1.0 / d.dac_v_per_code
        self._um0 = d.sensor_um0 + d.adc_v0 * d.sensor_um_per_v
        self._umlsb = d.adc_v_per_code * d.sensor_um_per_v
        self._tick = -1
        self._truth = False
        self._last_true: float | None = None

    # --- properties -------------------------------------------------------
    @property
    def info(self) -> BridgeInfo:
        return self._info

    @property
    def config(self) -> BridgeConfig | None:
        return self._cfg

    @property
    def phase(self) -> str:
        """open, configured, armed, servo or closed."""
        return self._phase

    @property
    def link_counters(self) -> dict[str, int]:
        """Host-side counts of the link: frames dropped by reason, stale replies (empty in process)."""
        dec = getattr(self._link, "dec", None)
        if dec is None:
            return {}
        c = dec.counts
        return {"good": c.good, "crc": c.crc, "framing": c.framing + c.short + c.length,
                "oversize": c.oversize, "stale_replies": int(getattr(self._link, "stale_replies", 0))}

    @property
    def true_position_um(self) -> float | None:
        """The twin's noise-free displacement; None on a real bench."""
        if self._phase == _CLOSED or not self._info.has_truth:
            return None
        t = self._link.true_position_um()
        return self._last_true if t is None else t

    # --- unit conversion (the HAL boundary) ---------------------------------
    def u_to_code(self, u_v: float) -> int:
        c = int(round((u_v - self._v0) * self._inv_vlsb))
        return 0 if c < 0 else (self._cmax if c > self._cmax else c)

    def code_to_u(self, code: int) -> float:
        return self._v0 + code * self._vlsb

    def codes_to_um(self, adc: np.ndarray) -> np.ndarray:
        return self._um0 + adc.astype(np.float64) * self._umlsb

    # --- lifecycle ----------------------------------------------------------
    def _require(self, what: str, *phases: str) -> None:
        if self._phase not in phases:
            raise LifecycleError(f"{what}() not allowed while the bridge is {self._phase}"
                                 f" (allowed when {' or '.join(phases)})")

    def wire_config(self, cfg: BridgeConfig) -> WireConfig:
        """Validate ``cfg`` against this bridge and convert it to raw units (ConfigError names the key)."""
        i = self._info
        if not isinstance(cfg.sample_rate_hz, int) or not i.min_rate_hz <= cfg.sample_rate_hz <= i.max_rate_hz:
            raise ConfigError(f"sample_rate_hz={cfg.sample_rate_hz!r}: must be an integer in "
                              f"{i.min_rate_hz}..{i.max_rate_hz}")
        lo_v, hi_v = i.u_range_v
        for key in ("u_min_v", "u_max_v", "safe_v"):
            v = getattr(cfg, key)
            if not (isinstance(v, (int, float)) and lo_v <= v <= hi_v):
                raise ConfigError(f"{key}={v!r}: must be within the DAC range {lo_v:g}..{hi_v:g} V")
        if not cfg.u_min_v < cfg.u_max_v:
            raise ConfigError(f"u_min_v={cfg.u_min_v} must be below u_max_v={cfg.u_max_v}")
        if not cfg.u_min_v <= cfg.safe_v <= cfg.u_max_v:
            raise ConfigError(f"safe_v={cfg.safe_v} must lie within u_min_v..u_max_v "
                              f"({cfg.u_min_v}..{cfg.u_max_v} V)")
        if not cfg.slew_v_per_s > 0:
            raise ConfigError(f"slew_v_per_s={cfg.slew_v_per_s!r}: must be > 0 (inf for no limit)")
        if not 1e-3 <= cfg.watchdog_s <= 60:
            raise ConfigError(f"watchdog_s={cfg.watchdog_s!r}: must be in 0.001..60 s")
        if not 1e-6 <= cfg.safe_ramp_s <= 10:
            raise ConfigError(f"safe_ramp_s={cfg.safe_ramp_s!r}: must be in 1e-6..10 s")
        if not isinstance(cfg.max_deadline_misses, int) or not 1 <= cfg.max_deadline_misses <= 65535:
            raise ConfigError(f"max_deadline_misses={cfg.max_deadline_misses!r}: must be an integer 1..65535")
        inv = self._inv_vlsb
        u_min_code = math.ceil((cfg.u_min_v - self._v0) * inv - 1e-9)
        u_max_code = math.floor((cfg.u_max_v - self._v0) * inv + 1e-9)
        safe_code = min(max(self.u_to_code(cfg.safe_v), u_min_code), u_max_code)
        if math.isinf(cfg.slew_v_per_s):
            slew = SLEW_UNLIMITED
        else:
            slew = int(cfg.slew_v_per_s / cfg.sample_rate_hz * inv * 65536)
            if slew < 1:
                raise ConfigError(f"slew_v_per_s={cfg.slew_v_per_s}: below one DAC LSB/65536 per tick")
            slew = min(slew, SLEW_UNLIMITED - 1)
        # a real bench has no truth to report: report_truth is then simply off
        flags = int(ConfigFlag.REPORT_TRUTH) if (cfg.report_truth and i.has_truth) else 0
        return WireConfig(cfg.sample_rate_hz, u_min_code, u_max_code, slew,
                          max(1000, round(cfg.watchdog_s * 1e6)), safe_code,
                          max(1, round(cfg.safe_ramp_s * 1e6)), cfg.max_deadline_misses, flags)

    def configure(self, cfg: BridgeConfig) -> WireConfig:
        """Send a configuration (only while disarmed). Returns what the device applied."""
        self._require("configure", _OPEN, _CONFIGURED)
        wire = self.wire_config(cfg)
        applied = self._link.configure(wire)
        self._cfg, self._wire = cfg, applied
        self._truth = bool(applied.flags & ConfigFlag.REPORT_TRUTH)
        self._phase = _CONFIGURED
        return applied

    def arm(self) -> None:
        if self._phase == _OPEN:
            raise LifecycleError("arm() needs a configuration first: call configure(BridgeConfig(...))")
        self._require("arm", _CONFIGURED)
        self._link.arm()
        self._phase = _ARMED

    def disarm(self) -> None:
        """Ramp the output to safe_v and stop accepting outputs. Safe to call in any open phase."""
        if self._phase == _CLOSED:
            raise LifecycleError("disarm() on a closed bridge")
        if self._phase in (_ARMED, _SERVO):
            self._phase = _CONFIGURED
            self._link.disarm()

    def close(self) -> None:
        """Disarm if armed, then release the link. Idempotent."""
        if self._phase == _CLOSED:
            return
        try:
            if self._phase in (_ARMED, _SERVO):
                try:
                    self._link.disarm()
                except BridgeError:
                    pass  # the device goes safe by its watchdog anyway
        finally:
            self._phase = _CLOSED
            try:
                self._link.close()
            except BridgeConnectionError:
                pass  # the link was already gone: closed is what we wanted

    def __enter__(self) -> Bridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def status(self) -> Status:
        """The device's state, fault and counters (also feeds the watchdog)."""
        self._require("status", _OPEN, _CONFIGURED, _ARMED, _SERVO)
        return self._link.status()

    keepalive = status

    def clear_fault(self) -> None:
        """Leave FAULT: the device is then configured and disarmed."""
        self._require("clear_fault", _OPEN, _CONFIGURED, _ARMED, _SERVO)
        self._link.clear_fault()
        self._phase = _CONFIGURED if self._cfg is not None else _OPEN

    def _faulted(self, exc: BaseException) -> None:
        if isinstance(exc, FaultError):
            self._phase = _CONFIGURED if self._cfg is not None else _OPEN

    # --- open loop ----------------------------------------------------------
    def stream(self, u_v: np.ndarray | list[float]) -> StreamResult:
        """Play ``u_v`` (V) at the configured rate, hardware-timed; return the sensor samples."""
        self._require("stream", _ARMED)
        u = np.asarray(u_v, dtype=np.float64).ravel()
        if len(u) == 0:
            raise DataError("stream() needs at least one sample of u_v")
        if not np.all(np.isfinite(u)):
            bad = int(np.flatnonzero(~np.isfinite(u))[0])
            raise DataError(f"stream(): u_v[{bad}] = {u[bad]} is not a finite voltage; nothing was sent")
        blocks = _CodeBlocks(u, self._info.max_block, self._v0, self._inv_vlsb, self._cmax)
        try:
            replies = self._link.stream_blocks(blocks, self._truth)
        except FaultError as e:
            self._faulted(e)
            raise
        adc = np.concatenate([r.adc for r in replies])
        flags = np.concatenate([r.flags for r in replies])
        truth = np.concatenate([r.truth for r in replies]).astype(np.float64) if self._truth else None
        if truth is not None and len(truth):
            self._last_true = float(truth[-1])
        return StreamResult(self.codes_to_um(adc), flags, adc, replies[0].first_tick, truth,
                            [r.fifo_level for r in replies])

    # --- closed loop --------------------------------------------------------
    def servo_begin(self) -> ServoSample:
        """Enter servo mode; returns the first sample (taken with the output held)."""
        self._require("servo_begin", _ARMED)
        try:
            s = self._link.servo_begin()
        except FaultError as e:
            self._faulted(e)
            raise
        self._phase = _SERVO
        return self._sample(s)

    def servo_step(self, u_v: float) -> ServoSample:
        """Answer the last sample with ``u_v``; it is applied at the next tick, whose sample returns."""
        if self._phase != _SERVO:
            self._require("servo_step", _SERVO)
        if not -1e6 < u_v < 1e6:                 # NaN and inf fail this too
            raise DataError(f"servo_step(u_v={u_v!r}): not a finite voltage; the output holds its last value")
        c = int(round((u_v - self._v0) * self._inv_vlsb))
        if c < 0:
            c = 0
        elif c > self._cmax:
            c = self._cmax
        try:
            s = self._link.servo_out(self._tick, c)
        except FaultError as e:
            self._faulted(e)
            raise
        tick, adc, applied, flags, truth = s
        self._tick = tick
        if self._truth:
            self._last_true = truth
        else:
            truth = None
        return _new_tuple(ServoSample, (tick, self._um0 + adc * self._umlsb, self._v0 + applied * self._vlsb,
                                        flags, truth))

    def _sample(self, s: tuple[int, int, int, int, float]) -> ServoSample:
        tick, adc, applied, flags, truth = s
        self._tick = tick
        t = truth if self._truth else None
        if t is not None:
            self._last_true = t
        return ServoSample(tick, self._um0 + adc * self._umlsb, self._v0 + applied * self._vlsb, flags, t)

    def servo_end(self) -> None:
        self._require("servo_end", _SERVO)
        self._phase = _ARMED
        self._link.servo_end()


__all__ = ["Bridge", "BridgeConfig", "BridgeInfo", "ServoSample", "StreamResult", "Link",
           "device_error", "fault_error", "BridgeConnectionError", "SampleFlag"]
