"""Message layer of the bridge protocol (docs/protocol.md §3–§8).

Every payload has a fixed layout packed with a precompiled little-endian ``struct.Struct``.
The dataclasses here are the decoded forms; hot-path messages (servo output and sample)
are plain tuples so a tick allocates nothing beyond them.
"""

from __future__ import annotations

import struct
from dataclasses import astuple, dataclass
from enum import IntEnum, IntFlag

from piezo_hil.protocol.framing import MAX_PAYLOAD


class Msg(IntEnum):
    """Message types. Host → device below 0x80; device → host from 0x80."""

    HELLO = 0x01
    CONFIGURE = 0x02
    ARM = 0x03
    DISARM = 0x04
    STREAM = 0x05
    SERVO_BEGIN = 0x06
    SERVO_OUT = 0x07
    SERVO_END = 0x08
    STATUS_REQ = 0x09
    CLEAR_FAULT = 0x0A
    PING = 0x0B

    HELLO_ACK = 0x81
    CONFIG_ACK = 0x82
    ACK = 0x83
    BLOCK = 0x85
    SAMPLE = 0x86
    STATUS = 0x89
    PONG = 0x8B
    FAULT = 0xEE
    ERROR = 0xFF


class State(IntEnum):
    """Device states (docs/protocol.md §4)."""

    IDLE = 0         # powered, not configured; output at the power-on safe code
    CONFIGURED = 1   # configured, disarmed; output held at the safe code
    ARMED = 2        # outputs allowed; holding the last output
    STREAMING = 3    # armed, playing the FIFO (real-time devices)
    SERVO = 4        # armed, closed-loop servo mode
    FAULT = 5        # went safe after a fault; CLEAR_FAULT to leave


class Err(IntEnum):
    """Error codes: every error the device can report has one (docs/protocol.md §8)."""

    OK = 0
    CRC = 1              # frame dropped: CRC mismatch
    FRAMING = 2          # frame dropped: COBS decoding failed
    OVERSIZE = 3         # frame dropped: longer than the length limit
    LENGTH = 4           # header length or message size wrong for its type
    UNKNOWN_TYPE = 5     # message type not defined in this version
    VERSION = 6          # host protocol major version not supported
    LIFECYCLE = 7        # command not allowed in the current state
    NOT_CONFIGURED = 8   # ARM before a successful CONFIGURE
    CONFIG = 9           # a CONFIGURE field is out of range (detail = field index)
    FAULTED = 10         # refused: the device is in FAULT (fault code in the reply)
    FIFO_OVERFLOW = 11   # STREAM block does not fit in the free FIFO space
    BLOCK_TOO_LONG = 12  # STREAM block longer than max_block
    STALE_TICK = 13      # SERVO_OUT answers a tick that is not the latest sample
    NOT_HANDSHAKEN = 14  # a command other than HELLO/PING/STATUS before HELLO


class Fault(IntEnum):
    """Fault codes: why the device went safe (docs/protocol.md §8.2)."""

    NONE = 0
    WATCHDOG = 1         # no valid frame for watchdog_s while armed
    DEADLINE = 2         # max_deadline_misses consecutive servo deadlines missed
    LINK_LOST = 3        # the transport reported the host gone (USB reset, port closed)
    INTERNAL = 4         # the firmware hit an internal inconsistency


class SampleFlag(IntFlag):
    """Per-sample flags (u8) in SAMPLE and BLOCK."""

    CLAMPED = 0x01       # requested code outside [u_min, u_max]: clamped, not applied
    SLEW_LIMITED = 0x02  # requested step exceeded the slew limit: applied rate-limited
    SATURATED = 0x04     # the ADC was at an end of its range
    MISSED = 0x08        # servo deadline missed: last output held
    UNDERRUN = 0x10      # streaming FIFO empty: last output held
    # bits 5..7 reserved (0)


class Cap(IntFlag):
    """Capability bits in HELLO_ACK."""

    TRUTH = 0x01         # emulator: can report the true (noise-free) position
    LOCKSTEP = 0x02      # emulator: virtual time, advances only on host exchanges
    REALTIME = 0x04      # hardware-paced sampling clock


class ConfigFlag(IntFlag):
    REPORT_TRUTH = 0x01  # append the true position (f32 µm) to SAMPLE and BLOCK (needs Cap.TRUTH)


class StreamFlag(IntFlag):
    LAST = 0x01          # last block of a stream: an empty FIFO after it is not an underrun


SLEW_UNLIMITED = 0xFFFFFFFF   # slew_q16 value meaning "no slew limit"


def _text(b: bytes) -> str:
    return b.rstrip(b"\x00").decode("ascii", "replace")


# --- HELLO / HELLO_ACK -------------------------------------------------------
HELLO = struct.Struct("<H")  # host protocol version


@dataclass(frozen=True)
class DeviceInfo:
    """HELLO_ACK payload: who the device is and how to convert its codes (§3)."""

    protocol_version: int
    firmware_version: int
    vendor: str
    model: str
    serial: str
    dac_bits: int
    adc_bits: int
    fifo_capacity: int       # samples
    max_block: int           # samples per STREAM/BLOCK message
    min_rate_hz: int
    max_rate_hz: int
    capabilities: int        # Cap bits
    dac_v0: float            # V at DAC code 0
    dac_v_per_code: float    # V per DAC LSB
    adc_v0: float            # sensor V at ADC code 0
    adc_v_per_code: float    # sensor V per ADC LSB
    sensor_um0: float        # µm at sensor 0 V
    sensor_um_per_v: float   # µm per sensor V

    @property
    def dac_max_code(self) -> int:
        return (1 << self.dac_bits) - 1

    @property
    def adc_max_code(self) -> int:
        return (1 << self.adc_bits) - 1


HELLO_ACK = struct.Struct("<HH16s16s16sBBHHIIH6d")


def encode_device_info(i: DeviceInfo) -> bytes:
    return HELLO_ACK.pack(i.protocol_version, i.firmware_version, i.vendor.encode("ascii"),
                          i.model.encode("ascii"), i.serial.encode("ascii"), i.dac_bits, i.adc_bits,
                          i.fifo_capacity, i.max_block, i.min_rate_hz, i.max_rate_hz, i.capabilities, i.dac_v0,
                          i.dac_v_per_code, i.adc_v0, i.adc_v_per_code, i.sensor_um0, i.sensor_um_per_v)


def decode_device_info(p: bytes) -> DeviceInfo:
    v = HELLO_ACK.unpack(p)
    return DeviceInfo(v[0], v[1], _text(v[2]), _text(v[3]), _text(v[4]), *v[5:])


# --- CONFIGURE / CONFIG_ACK --------------------------------------------------
@dataclass(frozen=True)
class WireConfig:
    """CONFIGURE payload in raw units (§5). The host converts V/s into these."""

    sample_rate_hz: int
    u_min_code: int
    u_max_code: int
    slew_q16: int            # max |Δcode| per tick × 65536; SLEW_UNLIMITED for none
    watchdog_us: int
    safe_code: int
    safe_ramp_us: int        # the safety ramp reaches safe_code within this time
    max_deadline_misses: int # consecutive servo misses that fault the device
    flags: int = 0           # ConfigFlag bits

    FIELDS = ("sample_rate_hz", "u_min_code", "u_max_code", "slew_q16", "watchdog_us",
              "safe_code", "safe_ramp_us", "max_deadline_misses", "flags")


CONFIG = struct.Struct("<IHHIIHIHH")


def encode_config(c: WireConfig) -> bytes:
    return CONFIG.pack(*astuple(c))


def decode_config(p: bytes) -> WireConfig:
    return WireConfig(*CONFIG.unpack(p))


# --- ACK, ERROR, FAULT ---------------------------------------------------------
ACK = struct.Struct("<BB")            # command type acknowledged, new state
ERROR = struct.Struct("<BBBBH")       # error code, offending type, state, fault, detail
FAULT = struct.Struct("<BBIH")        # fault code, state, tick, detail


# --- STREAM / BLOCK ------------------------------------------------------------
STREAM_HEAD = struct.Struct("<IHB")   # block id, n samples, StreamFlag bits; then n × u16 codes
BLOCK_HEAD = struct.Struct("<IIHHB")  # block id, first tick, n, FIFO level after, OR of flags
# then n × u16 ADC codes, n × u8 flags, and (REPORT_TRUTH) n × f32 true µm


@dataclass
class BlockReply:
    """A decoded BLOCK: the sensor samples taken while one STREAM block played out."""

    block_id: int
    first_tick: int
    fifo_level: int
    flags_or: int
    adc_codes: bytes | memoryview   # n × u16 LE (use numpy.frombuffer(..., '<u2'))
    flags: bytes                    # n × u8
    truth: bytes | None             # n × f32 LE or None


def encode_stream(block_id: int, codes_le_u16: bytes, flags: int = 0) -> bytes:
    return STREAM_HEAD.pack(block_id & 0xFFFFFFFF, len(codes_le_u16) // 2, flags) + codes_le_u16


def encode_block(block_id: int, first_tick: int, fifo_level: int, flags_or: int,
                 adc_le_u16: bytes, flags_u8: bytes, truth_le_f32: bytes | None) -> bytes:
    n = len(flags_u8)
    head = BLOCK_HEAD.pack(block_id & 0xFFFFFFFF, first_tick & 0xFFFFFFFF, n, fifo_level, flags_or)
    return head + adc_le_u16 + flags_u8 + (truth_le_f32 or b"")


def decode_block(p: bytes, with_truth: bool) -> BlockReply:
    block_id, first_tick, n, fifo, flags_or = BLOCK_HEAD.unpack_from(p, 0)
    h = BLOCK_HEAD.size
    want = h + 3 * n + (4 * n if with_truth else 0)
    if len(p) != want:
        raise ValueError(f"BLOCK of {n} samples must be {want} bytes, got {len(p)}")
    adc = p[h:h + 2 * n]
    flags = p[h + 2 * n:h + 3 * n]
    truth = p[h + 3 * n:] if with_truth else None
    return BlockReply(block_id, first_tick, fifo, flags_or, adc, flags, truth)


# --- SERVO ---------------------------------------------------------------------
SERVO_OUT = struct.Struct("<IH")      # tick answered, DAC code for the next tick
SAMPLE = struct.Struct("<IHHB")       # tick, ADC code, DAC code applied at this tick, flags
SAMPLE_TRUTH = struct.Struct("<IHHBf")  # ... + true position µm (REPORT_TRUTH)


# --- STATUS --------------------------------------------------------------------
@dataclass(frozen=True)
class Status:
    """STATUS payload (§8): state, fault and every counter."""

    state: int
    fault: int
    last_error: int          # Err of the last error reported or frame dropped
    fifo_level: int
    tick: int                # samples since power-on (u32, wraps)
    dac_code: int            # DAC code being applied now
    rx_frames: int
    crc_errors: int
    framing_errors: int      # COBS, short and length-field defects
    oversize_frames: int
    errors_replied: int      # ERROR replies sent
    clamped: int             # samples whose request was clamped to the limits
    slew_limited: int
    saturated: int
    underruns: int           # underrun episodes
    deadline_misses: int
    late_outputs: int        # SERVO_OUT that arrived after their tick had passed


STATUS = struct.Struct("<BBBHIH11I")


def encode_status(s: Status) -> bytes:
    return STATUS.pack(*astuple(s))


def decode_status(p: bytes) -> Status:
    return Status(*STATUS.unpack(p))


# Expected payload sizes for host→device messages (None: variable, checked by the handler).
REQUEST_SIZES: dict[int, int | None] = {
    Msg.HELLO: HELLO.size,
    Msg.CONFIGURE: CONFIG.size,
    Msg.ARM: 0,
    Msg.DISARM: 0,
    Msg.STREAM: None,
    Msg.SERVO_BEGIN: 0,
    Msg.SERVO_OUT: SERVO_OUT.size,
    Msg.SERVO_END: 0,
    Msg.STATUS_REQ: 0,
    Msg.CLEAR_FAULT: 0,
    Msg.PING: None,
}
