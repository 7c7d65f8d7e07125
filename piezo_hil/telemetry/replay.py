"""Read a recorded run back: numpy arrays per field for metrics and reports, or into Rerun.

:func:`load_run` reads a finished file through its summary section. A file whose writer died
has no footer; it is then read sequentially (the records a non-seeking reader sees) up to the
first incomplete record, and :attr:`RunData.finished` is False with the reason in
:attr:`RunData.problem`: every complete chunk is there, nothing after it.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from piezo_hil.errors import DataError
from piezo_hil.telemetry.mcap_sink import DECIMATED_TOPIC, EVENTS_TOPIC, SAMPLES_TOPIC
from piezo_hil.telemetry.publisher import Event, RunInfo, RunSummary, SampleBlock
from piezo_hil.telemetry.schema import FLOAT_CORE, LAYOUT_VERSION, SampleLayout, run_time

#: What a cut-off file can raise while being read record by record.
_READ_ERRORS = (McapError, struct.error, EOFError, ValueError, zlib.error, RuntimeError, KeyError)


@dataclass
class RunData:
    """A run read from MCAP. Sample arrays are in file order (``index`` is each sample's number)."""

    path: str
    finished: bool
    problem: str | None
    layout: SampleLayout
    index: np.ndarray
    columns: dict[str, np.ndarray]
    events: list[Event]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    decimated_count: int = 0
    losses: list[tuple[int, int]] = field(default_factory=list)
    event_log_ns: list[int] = field(default_factory=list)  # MCAP log time of each event

    # -- convenient views ----------------------------------------------------------------------
    def __getattr__(self, name: str) -> np.ndarray:
        cols = self.__dict__.get("columns", {})
        if name in cols:
            return cols[name]
        raise AttributeError(name)

    @property
    def n(self) -> int:
        return int(self.index.shape[0])

    @property
    def run_time_s(self) -> np.ndarray:
        """Run time that never goes back (a phase restarting ``t_s`` at 0 follows the previous one)."""
        rate = self.run.get("sample_rate_hz", "")
        return run_time(self.columns["t_s"], 1.0 / float(rate) if rate else None)

    @property
    def e_um(self) -> np.ndarray:
        """Tracking error e = y − y_d, µm."""
        return self.columns["y_um"] - self.columns["yd_um"]

    @property
    def terms(self) -> dict[str, np.ndarray]:
        return {n: self.columns[f] for n, f in zip(self.layout.term_names, self.layout.term_fields)}

    @property
    def theta(self) -> dict[str, np.ndarray]:
        return {n: self.columns[f] for n, f in zip(self.layout.theta_names, self.layout.theta_fields)}

    def _json_attachment(self, name: str) -> dict[str, Any] | None:
        data = self.attachments.get(name)
        return None if data is None else json.loads(data)

    @property
    def config(self) -> dict[str, Any] | None:
        return self._json_attachment("config.json")

    @property
    def model(self) -> dict[str, Any] | None:
        return self._json_attachment("model.json")

    @property
    def bridge_info(self) -> dict[str, Any] | None:
        return self._json_attachment("bridge.json")

    @property
    def run(self) -> dict[str, str]:
        return self.metadata.get("piezo_hil.run", {})

    @property
    def name(self) -> str:
        return self.run.get("name", Path(self.path).stem)

    @property
    def summary(self) -> dict[str, Any] | None:
        """The end-of-run summary the writer stored (None if the writer did not finish)."""
        s = self.metadata.get("piezo_hil.summary")
        if s is None:
            return None
        return {
            "samples": int(s["samples"]),
            "events": int(s["events"]),
            "lost": int(s["lost"]),
            "lost_by_sink": json.loads(s["lost_by_sink"]),
            "sink_errors": json.loads(s["sink_errors"]),
            "duration_s": float(s["duration_s"]),
        }

    def rows(self) -> np.ndarray:
        """The samples as an (n, width) array in the publisher's row layout."""
        lay = self.layout
        fields = list(FLOAT_CORE) + ["flags"] + list(lay.term_fields) + list(lay.theta_fields)
        return np.column_stack([self.columns[f].astype(np.float64) for f in fields]) if self.n else np.empty((0, lay.width))

    def run_info(self) -> RunInfo:
        r = self.run
        rate = r.get("sample_rate_hz", "")
        return RunInfo(
            name=self.name,
            run_id=r.get("run_id", ""),
            layout=self.layout,
            started_unix_ns=int(r.get("started_unix_ns", "0")),
            config=self.config,
            model=self.model,
            bridge_info=self.bridge_info,
            sample_rate_hz=float(rate) if rate else None,
            software_version=r.get("software_version", "?"),
        )


def _records_until_cut(f: Any) -> tuple[list[Any], str]:
    """Every complete record of a file without a valid footer, and why reading stopped."""
    out: list[Any] = []
    try:
        for rec in StreamReader(f, validate_crcs=True).records:
            out.append(rec)
    except _READ_ERRORS as exc:
        return out, f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return out, "no footer"


def load_run(path: str | Path, *, strict: bool = False) -> RunData:
    """Read a run's MCAP. ``strict``: raise :class:`DataError` if the file was not finished."""
    path = str(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[tuple[Channel, Message]] = []
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    finished = True
    problem: str | None = None
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise McapError("no summary section")
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                messages.append((channel, message))
            for m in reader.iter_metadata():
                metadata[m.name] = dict(m.metadata)
            for a in reader.iter_attachments():
                attachments[a.name] = bytes(a.data)
        except _READ_ERRORS as exc:
            finished = False
            messages.clear()
            metadata.clear()
            attachments.clear()
            f.seek(0)
            records, why = _records_until_cut(f)
            problem = (
                f"the file was not finished (writer stopped before the footer; {exc or type(exc).__name__}); "
                f"read up to the last complete record ({why})"
            )
            for rec in records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is not None:
                        messages.append((ch, rec))
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    attachments[rec.name] = bytes(rec.data)
    if strict and not finished:
        raise DataError(f"{path}: {problem}")
    return _assemble(path, finished, problem, messages, metadata, attachments)


def _assemble(
    path: str,
    finished: bool,
    problem: str | None,
    messages: list[tuple[Channel, Message]],
    metadata: dict[str, dict[str, str]],
    attachments: dict[str, bytes],
) -> RunData:
    layout: SampleLayout | None = None
    blocks: list[tuple[int, dict[str, np.ndarray]]] = []
    events: list[Event] = []
    event_ns: list[int] = []
    decimated = 0
    for ch, msg in messages:
        if ch.topic == SAMPLES_TOPIC:
            if layout is None:
                if ch.metadata.get("layout") != LAYOUT_VERSION:
                    raise DataError(f"{path}: /samples layout {ch.metadata.get('layout')!r} is not {LAYOUT_VERSION!r}")
                layout = SampleLayout(
                    tuple(json.loads(ch.metadata["term_names"])), tuple(json.loads(ch.metadata["theta_names"]))
                )
            blocks.append(layout.decode_block(msg.data))
        elif ch.topic == EVENTS_TOPIC:
            d = json.loads(msg.data)
            events.append(Event(t_s=float(d["t_s"]), kind=d["kind"], message=d["message"], fields=d.get("fields", {})))
            event_ns.append(int(msg.log_time))
        elif ch.topic == DECIMATED_TOPIC:
            decimated += 1
    if layout is None:
        run = metadata.get("piezo_hil.run", {})
        layout = SampleLayout(
            tuple(json.loads(run.get("term_names", "[]"))), tuple(json.loads(run.get("theta_names", "[]")))
        )
    fields = list(FLOAT_CORE) + list(layout.term_fields) + list(layout.theta_fields) + ["flags"]
    if blocks:
        index = np.concatenate([np.arange(fi, fi + len(c["t_s"]), dtype=np.int64) for fi, c in blocks])
        columns = {f: np.concatenate([c[f] for _, c in blocks]) for f in fields}
    else:
        index = np.zeros(0, dtype=np.int64)
        columns = {f: np.zeros(0, dtype=np.uint32 if f == "flags" else np.float64) for f in fields}
    losses: list[tuple[int, int]] = []
    if index.size:
        if index[0] > 0:
            losses.append((0, int(index[0])))
        d = np.diff(index)
        for k in np.nonzero(d > 1)[0]:
            losses.append((int(index[k] + 1), int(d[k] - 1)))
    total = metadata.get("piezo_hil.summary", {}).get("samples")
    end = int(index[-1]) + 1 if index.size else 0
    if total is not None and int(total) > end:  # lost at the very end: no later sample shows the gap
        losses.append((end, int(total) - end))
    return RunData(path, finished, problem, layout, index, columns, events, metadata, attachments, decimated, losses,
                   event_ns)


def replay_to_rerun(
    path: str | Path,
    *,
    save: str | Path | None = None,
    connect_url: str | None = None,
    spawn: bool = False,
    block_size: int = 8192,
    **rerun_options: Any,
) -> RunSummary:
    """Open a recorded run in Rerun with the live blueprint (a viewer, a gRPC server, or an .rrd)."""
    from piezo_hil.telemetry.rerun_sink import RerunSink

    run = load_run(path)
    info = run.run_info()
    sink = RerunSink(save=save, connect_url=connect_url, spawn=spawn, **rerun_options)
    sink.open_run(info)
    rows = run.rows()
    # events interleaved with the blocks in run-time order (the MCAP log times never go back)
    t0 = info.started_unix_ns
    ev_t = [(ns - t0) / 1e9 for ns in run.event_log_ns]
    order = sorted(range(len(run.events)), key=lambda q: ev_t[q])
    evs = [run.events[q] for q in order]
    ev_t = [ev_t[q] for q in order]
    k = 0
    t = run.run_time_s
    for i in range(0, run.n, block_size):
        j = min(run.n, i + block_size)
        while k < len(evs) and ev_t[k] <= t[j - 1] + 1e-9:
            sink.write_event(evs[k])
            k += 1
        sink.write_block(SampleBlock(int(run.index[i]), rows[i:j]))
    for ev in evs[k:]:
        sink.write_event(ev)
    if not run.finished:
        sink.write_event(Event(float(run.t_s[-1]) if run.n else 0.0, "telemetry.unfinished", run.problem or "unfinished"))
    s = run.summary or {}
    summary = RunSummary(
        name=run.name,
        run_id=info.run_id,
        samples=run.n,
        events=len(run.events),
        lost=int(s.get("lost", 0)),
        lost_by_sink=dict(s.get("lost_by_sink", {})),
        sink_errors=dict(s.get("sink_errors", {})),
        path=str(save) if save else None,
        duration_s=float(s.get("duration_s", 0.0)),
    )
    sink.close_run(summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    """``python -m piezo_hil.telemetry.replay RUN.mcap [--save OUT.rrd] [--connect URL] [--spawn]``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m piezo_hil.telemetry.replay", description=main.__doc__)
    p.add_argument("mcap", help="a run recorded by the MCAP sink")
    p.add_argument("--save", help="write an .rrd file")
    p.add_argument("--connect", metavar="URL", help="stream to a Rerun viewer/server (rerun+http://HOST:PORT/proxy)")
    p.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer (needs a display)")
    p.add_argument("--max-rate-hz", type=float, default=10_000.0, help="time-series rate shown in the viewer")
    a = p.parse_args(argv)
    if not (a.save or a.connect or a.spawn):
        p.error("give --save, --connect or --spawn")
    s = replay_to_rerun(a.mcap, save=a.save, connect_url=a.connect, spawn=a.spawn, max_rate_hz=a.max_rate_hz)
    print(f"replayed {s.samples} samples and {s.events} events of run {s.name!r}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
