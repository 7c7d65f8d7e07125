"""MCAP sink: one file per run, every sample at full rate, readable even if the writer dies.

Channels
    ``/samples``            every sample, one CDR message (ros2msg schema) per block of samples
    ``/samples/decimated``  JSON (jsonschema), one message every ``json_rate_hz``, for Foxglove plots
    ``/events``             JSON (jsonschema): phase changes, faults, deadline misses, losses

Stored beside the samples: metadata ``piezo_hil.run`` (name, id, software version, layout),
``piezo_hil.bridge`` (the bridge's identity) and, at the end, ``piezo_hil.summary`` (counts and
losses); attachments ``config.json``, ``model.json``, ``bridge.json``. Chunks are lz4
(or zstd) compressed and indexed; the writer closes the open chunk at least every ``flush_s`` so a killed
writer leaves every closed chunk readable.
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType, Writer

from piezo_hil.errors import ConfigError
from piezo_hil.telemetry.publisher import Event, RunInfo, RunSummary, SampleBlock
from piezo_hil.telemetry.schema import CORE_FIELDS, LAYOUT_VERSION, SAMPLES_SCHEMA_NAME, RunClock, SampleLayout

SAMPLES_TOPIC = "/samples"
DECIMATED_TOPIC = "/samples/decimated"
EVENTS_TOPIC = "/events"

_TIMESTAMP_SCHEMA = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
_EVENT_SCHEMA = {
    "type": "object",
    "title": "piezo_hil.Event",
    "properties": {
        "timestamp": _TIMESTAMP_SCHEMA,
        "t_s": {"type": "number", "description": "run time, s"},
        "kind": {"type": "string"},
        "message": {"type": "string"},
        "fields": {"type": "object"},
    },
}


def decimated_schema(layout: SampleLayout) -> dict[str, Any]:
    """JSON Schema of a ``/samples/decimated`` message (Foxglove plots ``/samples/decimated.e_um``)."""
    num = {"type": ["number", "null"]}
    props: dict[str, Any] = {"timestamp": _TIMESTAMP_SCHEMA, "index": {"type": "integer"}}
    for f in CORE_FIELDS:
        props[f] = {"type": "integer"} if f == "flags" else num
    props["e_um"] = {**num, "description": "tracking error y - y_d, µm"}
    props["terms"] = {"type": "object", "properties": {n: num for n in layout.term_names}}
    props["theta"] = {"type": "object", "properties": {n: num for n in layout.theta_names}}
    return {"type": "object", "title": "piezo_hil.Sample", "properties": props}


def _jsonable(x: Any) -> Any:
    """Config/model/bridge dicts as JSON (numpy values, tuples, paths become plain JSON)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if x is None or isinstance(x, (str, int, float, bool)):
        return x
    if hasattr(x, "__dataclass_fields__"):
        return _jsonable({k: getattr(x, k) for k in x.__dataclass_fields__})
    return str(x)


def _flat_str(d: Any) -> dict[str, str]:
    """A mapping as MCAP metadata (string → string); nested values as JSON."""
    if d is None:
        return {}
    out: dict[str, str] = {}
    for k, v in dict(d).items():
        v = _jsonable(v)
        out[str(k)] = v if isinstance(v, str) else json.dumps(v)
    return out


_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


class McapSink:
    """Writes a run to ``<out_dir>/<start>_<name>_<id>.mcap`` (or to ``path`` if given)."""

    name = "mcap"

    def __init__(
        self,
        out_dir: str | Path = ".",
        *,
        path: str | Path | None = None,
        chunk_size: int = 4 << 20,
        compression: str = "lz4",
        flush_s: float = 1.0,
        json_rate_hz: float = 100.0,
    ) -> None:
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ConfigError(f"mcap compression {compression!r} is not one of {sorted(comp)}")
        if json_rate_hz < 0:
            raise ConfigError(f"mcap json_rate_hz must be >= 0, got {json_rate_hz}")
        self._out_dir = Path(out_dir)
        self._explicit = Path(path) if path is not None else None
        self._chunk_size = chunk_size
        self._compression = comp[compression]
        self._flush_s = flush_s
        self._json_rate_hz = json_rate_hz
        self._path: Path | None = None
        self._f: IO[bytes] | None = None
        self._w: Writer | None = None
        self._seq = 0
        self._stride = 0  # decimation stride of the JSON channel (0: not known yet)
        self._last_flush = 0.0
        self._t_last_s = 0.0
        self._dec_pending: tuple[SampleBlock, np.ndarray] | None = None

    @property
    def path(self) -> str | None:
        return str(self._path) if self._path is not None else None

    def _time_ns(self, t_s: float) -> int:
        return self._t0_ns + max(0, int(round(t_s * 1e9)))

    def open_run(self, info: RunInfo) -> None:
        self._info = info
        self._layout = info.layout
        self._t0_ns = info.started_unix_ns
        self._clock = RunClock(1.0 / info.sample_rate_hz if info.sample_rate_hz else 0.0)
        if self._explicit is not None:
            path = self._explicit
        else:
            stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(info.started_unix_ns / 1e9))
            path = self._out_dir / f"{stamp}_{_SAFE.sub('_', info.name)}_{info.run_id[:8]}.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        self._path = path
        self._f = open(path, "wb")
        w = Writer(self._f, chunk_size=self._chunk_size, compression=self._compression)
        self._w = w
        w.start(profile="", library=f"piezo-hil {info.software_version}")
        lay = info.layout
        sid = w.register_schema(SAMPLES_SCHEMA_NAME, "ros2msg", lay.ros2msg().encode())
        self._ch_samples = w.register_channel(
            SAMPLES_TOPIC,
            "cdr",
            sid,
            metadata={
                "layout": LAYOUT_VERSION,
                "term_names": json.dumps(list(lay.term_names)),
                "theta_names": json.dumps(list(lay.theta_names)),
            },
        )
        esid = w.register_schema("piezo_hil.Event", "jsonschema", json.dumps(_EVENT_SCHEMA).encode())
        self._ch_events = w.register_channel(EVENTS_TOPIC, "json", esid)
        self._ch_dec: int | None = None
        if self._json_rate_hz > 0:
            dsid = w.register_schema("piezo_hil.Sample", "jsonschema", json.dumps(decimated_schema(lay)).encode())
            self._ch_dec = w.register_channel(DECIMATED_TOPIC, "json", dsid)
            self._tpl = self._json_template()
            if info.sample_rate_hz:
                self._stride = max(1, int(round(info.sample_rate_hz / self._json_rate_hz)))
        w.add_metadata(
            "piezo_hil.run",
            {
                "name": info.name,
                "run_id": info.run_id,
                "software": "piezo-hil",
                "software_version": info.software_version,
                "python_version": info.python_version,
                "started_unix_ns": str(info.started_unix_ns),
                "sample_rate_hz": "" if info.sample_rate_hz is None else repr(float(info.sample_rate_hz)),
                "layout": LAYOUT_VERSION,
                "term_names": json.dumps(list(lay.term_names)),
                "theta_names": json.dumps(list(lay.theta_names)),
            },
        )
        if info.bridge_info is not None:
            w.add_metadata("piezo_hil.bridge", _flat_str(info.bridge_info))
        for fname, obj in (("config.json", info.config), ("model.json", info.model), ("bridge.json", info.bridge_info)):
            if obj is not None:
                data = json.dumps(_jsonable(dict(obj)), indent=1, sort_keys=True).encode()
                w.add_attachment(info.started_unix_ns, info.started_unix_ns, fname, "application/json", data)
        w.flush()
        self._last_flush = time.monotonic()

    def write_block(self, block: SampleBlock) -> None:
        w = self._w
        assert w is not None
        rows = block.rows
        if self._clock.dt_s == 0.0 and block.n > 1:
            d = np.diff(rows[:, 0])
            d = d[d > 0]
            self._clock.dt_s = float(np.median(d)) if d.size else 0.0
        run_t = self._clock.map(rows[:, 0])  # log times never go back, even if t_s restarts
        t_ns = self._time_ns(float(run_t[0]))
        w.add_message(self._ch_samples, t_ns, self._layout.encode_block_view(block.first_index, rows), t_ns,  # type: ignore[arg-type]
                      self._seq)
        self._seq += 1
        self._t_last_s = float(rows[-1, 0])
        if self._ch_dec is not None:
            self._write_decimated(block, run_t)
        self._maybe_flush()

    def _json_template(self) -> str:
        """A %-format for one finite sample: the JSON of :func:`decimated_schema`, built once per run."""
        lay = self._layout
        core = ",".join(f'"{f}":%d' if f == "flags" else f'"{f}":%r' for f in CORE_FIELDS)
        terms = ",".join(f"{json.dumps(n)}:%r" for n in lay.term_names)
        theta = ",".join(f"{json.dumps(n)}:%r" for n in lay.theta_names)
        tpl = '{"timestamp":{"sec":%d,"nsec":%d},"index":%d,' + core + ',"e_um":%r,'
        return tpl + '"terms":{' + terms + '},"theta":{' + theta + "}}"

    def _write_decimated(self, block: SampleBlock, run_t: np.ndarray) -> None:
        if self._stride == 0:  # the rate is not known: learn it from the first two samples
            first = self._dec_pending
            if first is not None and first[0].first_index + first[0].n == block.first_index:
                block = SampleBlock(first[0].first_index, np.concatenate([first[0].rows, block.rows]))
                run_t = np.concatenate([first[1], run_t])
            self._dec_pending = None
            if block.n < 2:
                self._dec_pending = (block, run_t)
                return
            dt = (block.rows[1, 0] - block.rows[0, 0])
            self._stride = max(1, int(round(1.0 / (dt * self._json_rate_hz)))) if dt > 0 else 1
        rows = block.rows
        s = self._stride
        start = (-block.first_index) % s
        sub = rows[start::s]
        if not len(sub):
            return
        lay = self._layout
        nt = len(lay.term_names)
        base = len(CORE_FIELDS)
        w = self._w
        assert w is not None and self._ch_dec is not None
        tpl = self._tpl
        t_ns = self._t0_ns + np.maximum(0, np.round(run_t[start::s] * 1e9)).astype(np.int64)
        finite = np.isfinite(sub).all(axis=1)
        e = sub[:, 2] - sub[:, 4]
        vals = sub.tolist()
        for k, r in enumerate(vals):
            tn = int(t_ns[k])
            idx = block.first_index + start + k * s
            if finite[k]:
                r[6] = int(r[6])
                text = tpl % (tn // 1_000_000_000, tn % 1_000_000_000, idx, *r[:base], float(e[k]), *r[base:])
            else:  # NaN/inf are not JSON: write null through the json module
                rr = [None if not math.isfinite(v) else v for v in r]
                ek = float(e[k])
                msg = {
                    "timestamp": {"sec": tn // 1_000_000_000, "nsec": tn % 1_000_000_000},
                    "index": idx,
                    **{f: rr[i] for i, f in enumerate(CORE_FIELDS)},
                    "e_um": ek if math.isfinite(ek) else None,
                    "terms": dict(zip(lay.term_names, rr[base : base + nt])),
                    "theta": dict(zip(lay.theta_names, rr[base + nt :])),
                }
                msg["flags"] = int(msg["flags"] or 0)
                text = json.dumps(msg, separators=(",", ":"))
            w.add_message(self._ch_dec, tn, text.encode(), tn)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self._flush_s:
            assert self._w is not None
            self._w.flush()
            self._last_flush = now

    def write_event(self, event: Event) -> None:
        assert self._w is not None
        t_ns = self._time_ns(self._clock.at(event.t_s))
        msg = {
            "timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
            "t_s": event.t_s,
            "kind": event.kind,
            "message": event.message,
            "fields": _jsonable(dict(event.fields)),
        }
        self._w.add_message(self._ch_events, t_ns, json.dumps(msg).encode(), t_ns)
        self._maybe_flush()

    def write_loss(self, first_index: int, count: int, reason: str) -> None:
        t_s = self._t_last_s
        self.write_event(
            Event(
                t_s=t_s,
                kind="telemetry.loss",
                message=f"{count} samples lost by the MCAP sink ({reason}) from index {first_index}",
                fields={"first_index": first_index, "count": count, "reason": reason, "sink": self.name},
            )
        )

    def close_run(self, summary: RunSummary) -> None:
        if self._w is None:
            return
        self._w.add_metadata(
            "piezo_hil.summary",
            {
                "samples": str(summary.samples),
                "events": str(summary.events),
                "lost": str(summary.lost),
                "lost_by_sink": json.dumps(summary.lost_by_sink),
                "sink_errors": json.dumps(summary.sink_errors),
                "duration_s": repr(summary.duration_s),
            },
        )
        self._w.finish()
        assert self._f is not None
        self._f.close()
        self._w = None
