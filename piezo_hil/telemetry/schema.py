"""What a run's samples look like, in memory and on disk.

A sample row holds, in this order (one float64 each in memory):

    t_s, u_v, y_um, y_true_um, yd_um, yd_dot_um_s, flags, <terms...>, <theta...>

The tracking error e = y − y_d is derived and never stored at full rate.

On disk (MCAP channel ``/samples``) a *block* of N consecutive rows is one message, encoded as
a ROS 2 message in CDR (little endian) whose fields are columns: ``uint64 first_index`` followed
by one ``float64[]`` per float column and a ``uint32[] flags``. The schema text is generated per
run (it names that run's controller terms and parameter estimates), so every file describes
itself; any CDR/ros2msg decoder (Foxglove, ``mcap-ros2-support``) can read it, and our own
codec below encodes and decodes a block with a handful of numpy copies.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field

import numpy as np

from piezo_hil.errors import DataError

CORE_FIELDS: tuple[str, ...] = ("t_s", "u_v", "y_um", "y_true_um", "yd_um", "yd_dot_um_s", "flags")
"""The fixed leading columns of a sample row (``flags`` is an integer stored as float64 in memory)."""

FLOAT_CORE: tuple[str, ...] = ("t_s", "u_v", "y_um", "y_true_um", "yd_um", "yd_dot_um_s")
FLAGS_COL = CORE_FIELDS.index("flags")

SAMPLES_SCHEMA_NAME = "piezo_hil_msgs/msg/SampleBlock"
LAYOUT_VERSION = "piezo_hil.samples.v1"

_CDR_LE_HEADER = b"\x00\x01\x00\x00"
_IDENT = re.compile(r"[^a-z0-9_]+")


def _ident(prefix: str, name: str) -> str:
    """A ros2msg field name (lower case, alphanumerics and underscores) for a user-given name."""
    s = _IDENT.sub("_", name.lower()).strip("_")
    return f"{prefix}_{s}" if s else prefix


@dataclass(frozen=True)
class SampleLayout:
    """The columns of one run: core fields, then the controller's terms, then θ̂."""

    term_names: tuple[str, ...] = ()
    theta_names: tuple[str, ...] = ()
    term_fields: tuple[str, ...] = field(init=False)
    theta_fields: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        for kind, names in (("term", self.term_names), ("theta", self.theta_names)):
            if len(set(names)) != len(names):
                raise DataError(f"duplicate {kind} names in {list(names)}")
        tf = self._unique("term", self.term_names)
        thf = self._unique("theta", self.theta_names)
        object.__setattr__(self, "term_fields", tf)
        object.__setattr__(self, "theta_fields", thf)

    @staticmethod
    def _unique(prefix: str, names: tuple[str, ...]) -> tuple[str, ...]:
        out: list[str] = []
        for n in names:
            f = _ident(prefix, n)
            base, k = f, 2
            while f in out:
                f, k = f"{base}_{k}", k + 1
            out.append(f)
        return tuple(out)

    @property
    def width(self) -> int:
        """Number of float64 values in one in-memory row."""
        return len(CORE_FIELDS) + len(self.term_names) + len(self.theta_names)

    @property
    def columns(self) -> tuple[str, ...]:
        """Row column names (terms and θ̂ as ``term:<name>``, ``theta:<name>``)."""
        return (
            CORE_FIELDS
            + tuple(f"term:{n}" for n in self.term_names)
            + tuple(f"theta:{n}" for n in self.theta_names)
        )

    @property
    def float_fields(self) -> tuple[str, ...]:
        """The ros2msg names of the float64[] fields, in wire order."""
        return FLOAT_CORE + self.term_fields + self.theta_fields

    def float_row_index(self) -> np.ndarray:
        """Indices into a row of the float columns, in wire order (everything but flags)."""
        return np.array([i for i in range(self.width) if i != FLAGS_COL], dtype=np.intp)

    def ros2msg(self) -> str:
        """The ros2msg schema text of a block message."""
        lines = [
            "# A block of consecutive control-loop samples, one array per column.",
            "# first_index: index of the first sample of the block in the run (0-based).",
            "uint64 first_index",
        ]
        lines += [f"float64[] {f}" for f in self.float_fields]
        lines.append("uint32[] flags")
        return "\n".join(lines) + "\n"

    # --- codec ----------------------------------------------------------------------------------
    def encode_block(self, first_index: int, rows: np.ndarray) -> bytes:
        """CDR bytes of a block; ``rows`` is (N, width) float64."""
        return bytes(self.encode_block_view(first_index, rows))

    def encode_block_view(self, first_index: int, rows: np.ndarray) -> memoryview:
        """The CDR of :meth:`encode_block` as a view of one new buffer: two strided copies of
        the rows (numpy copies without holding the interpreter lock), no joins or re-copies."""
        n = rows.shape[0]
        nf = self.width - 1
        # header (12 bytes: encapsulation + uint64), then each float64[] as: uint32 length, 4 pad
        # bytes (align 8), n doubles -> (n + 1) doubles; then uint32[] flags: length + n values
        size = 12 + nf * 8 * (n + 1) + 4 * (n + 1)
        out = np.empty(size + 4, dtype=np.uint8)[4:]  # the doubles at byte 12 land 8-aligned in memory
        out[:4] = np.frombuffer(_CDR_LE_HEADER, np.uint8)
        out[4:12] = np.frombuffer(struct.pack("<Q", first_index), np.uint8)
        mat = out[12 : 12 + nf * 8 * (n + 1)].view(np.float64).reshape(nf, n + 1)
        heads = mat.view(np.uint32)
        heads[:, 0] = n
        heads[:, 1] = 0
        mat[:FLAGS_COL, 1:] = rows[:, :FLAGS_COL].T
        mat[FLAGS_COL:, 1:] = rows[:, FLAGS_COL + 1 :].T
        flags = out[12 + nf * 8 * (n + 1) :].view(np.uint32)
        flags[0] = n
        flags[1:] = rows[:, FLAGS_COL]
        return memoryview(out)

    def decode_block(self, data: bytes | memoryview) -> tuple[int, dict[str, np.ndarray]]:
        """(first_index, {field: column}) from CDR bytes written by :meth:`encode_block`."""
        buf = memoryview(data)
        if len(buf) < 16 or bytes(buf[:4]) != _CDR_LE_HEADER:
            raise DataError("sample block is not little-endian CDR (bad encapsulation header)")
        (first_index,) = struct.unpack_from("<Q", buf, 4)
        (n,) = struct.unpack_from("<I", buf, 12)
        nf = self.width - 1
        expect = 12 + nf * 8 * (n + 1) + 4 * (n + 1)
        if len(buf) != expect:
            raise DataError(
                f"sample block of {len(buf)} bytes does not match the layout "
                f"({nf} float columns of {n} samples need {expect} bytes)"
            )
        mat = np.frombuffer(buf, dtype=np.float64, count=nf * (n + 1), offset=12).reshape(nf, n + 1)
        lens = mat.view(np.uint32)[:, 0]
        if np.any(lens != n):
            raise DataError(f"sample block columns have unequal lengths {sorted(set(lens.tolist()))}")
        cols = {name: mat[k, 1:] for k, name in enumerate(self.float_fields)}
        flags = np.frombuffer(buf, dtype=np.uint32, count=n + 1, offset=12 + nf * 8 * (n + 1))
        cols["flags"] = flags[1:]
        return int(first_index), cols


class RunClock:
    """Run time that never goes back: a procedure may restart ``t_s`` at 0 between phases.

    Each sample whose ``t_s`` is below the previous one starts a new phase, placed one sample
    period ``dt_s`` after the previous sample. Recorded ``t_s`` stays as given; this time is for
    timelines (MCAP log times, Rerun's ``time``, report axes).
    """

    def __init__(self, dt_s: float = 0.0) -> None:
        self.dt_s = dt_s
        self.offset_s = 0.0
        self._last_raw: float | None = None

    def map(self, t_s: np.ndarray) -> np.ndarray:
        """Run times of consecutive samples (advances the clock)."""
        t = np.asarray(t_s, dtype=np.float64)
        if t.size == 0:
            return t.copy()
        first_prev = t[0] if self._last_raw is None else self._last_raw
        if t[0] >= first_prev and not (t[1:] < t[:-1]).any():  # no restart in this block: one pass
            self._last_raw = float(t[-1])
            return t + self.offset_s
        prev = np.concatenate(([first_prev], t[:-1]))
        shifts = np.where(t < prev, prev + self.dt_s - t, 0.0)
        out = t + self.offset_s + np.cumsum(shifts)
        self.offset_s += float(shifts.sum())
        self._last_raw = float(t[-1])
        return out

    def at(self, t_s: float) -> float:
        """Run time of an event stamped ``t_s`` (current phase; does not advance the clock)."""
        return t_s + self.offset_s


def run_time(t_s: np.ndarray, dt_s: float | None = None) -> np.ndarray:
    """:class:`RunClock` over a whole run; ``dt_s`` defaults to the median positive step."""
    t = np.asarray(t_s, dtype=np.float64)
    if dt_s is None:
        d = np.diff(t)
        d = d[d > 0]
        dt_s = float(np.median(d)) if d.size else 0.0
    return RunClock(dt_s).map(t)
