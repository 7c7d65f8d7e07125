"""Rerun sink: a run live in a viewer (spawned, or a gRPC server by URL) and/or saved as ``.rrd``.

Samples go out in columns (``send_columns`` with one ``TimeColumn`` on the ``time`` timeline,
run time in s), coalesced to one send every ``send_interval_s``. The viewer may be given fewer
points than the loop produced (``max_rate_hz`` for the time series, ``loop_rate_hz`` for the
hysteresis loop); that decimation is for the viewer only — the MCAP sink keeps every sample.

Entities: ``/position/{y_um,yd_um,y_true_um}``, ``/error/e_um``, ``/control/u_v``,
``/theta/<name>``, ``/terms/<name>``, ``/status/flags``, ``/loop`` (points (u_v, −y_um): a 2D
view draws y downwards, so y is negated to make the loop read the usual way up), ``/events``
(text log) and ``/run`` (the run's configuration, model and bridge as a text document).
"""

from __future__ import annotations

import json
import math
import socket
import time
import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from piezo_hil.errors import ConfigError
from piezo_hil.telemetry.publisher import Event, RunInfo, RunSummary, SampleBlock
from piezo_hil.telemetry.schema import RunClock, SampleLayout

APP_ID = "piezo-hil"
TIMELINE = "time"
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"

_COLORS = {"y_um": (31, 119, 180), "yd_um": (214, 39, 40), "y_true_um": (120, 120, 120)}
_LABELS = {"y_um": "y measured (µm)", "yd_um": "y_d reference (µm)", "y_true_um": "y true, twin only (µm)"}


def blueprint() -> rrb.Blueprint:
    """The panels of a run: position and reference, error, input, θ̂, loop, events."""
    loop_range = rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/position", name="Position and reference (µm)"),
                rrb.TimeSeriesView(origin="/error", name="Tracking error e = y − y_d (µm)"),
                rrb.TimeSeriesView(origin="/control", name="Control voltage u (V)"),
            ),
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="/theta", name="Parameter estimates θ̂"),
                    rrb.TimeSeriesView(origin="/terms", name="Controller terms"),
                    rrb.TimeSeriesView(origin="/status", name="Status flags"),
                ),
                rrb.Spatial2DView(origin="/loop", name="Hysteresis loop: y (up) against u", time_ranges=loop_range),
                rrb.TextLogView(origin="/events", name="Events"),
            ),
        ),
        collapse_panels=True,
    )


def _level(kind: str) -> str:
    k = kind.lower()
    if "fault" in k or "error" in k:
        return "ERROR"
    if "loss" in k or "miss" in k or "warn" in k or "unfinished" in k:
        return "WARN"
    return "INFO"


class RerunSink:
    """Sends a run to Rerun. Give ``save`` (an .rrd path), ``connect_url`` or ``spawn=True``."""

    name = "rerun"

    def __init__(
        self,
        *,
        save: str | Path | None = None,
        connect_url: str | None = None,
        spawn: bool = False,
        max_rate_hz: float = 5_000.0,
        loop_rate_hz: float = 1_000.0,
        send_interval_s: float = 0.2,
        queue_samples: int | None = None,
        flush_timeout_s: float = 5.0,
    ) -> None:
        if save is None and connect_url is None and not spawn:
            raise ConfigError("rerun sink needs a destination: save=PATH.rrd, connect_url=URL or spawn=True")
        if spawn and connect_url is not None:
            raise ConfigError("rerun sink: give either spawn=True or connect_url, not both")
        if max_rate_hz <= 0 or loop_rate_hz <= 0:
            raise ConfigError(f"rerun max_rate_hz and loop_rate_hz must be > 0, got {max_rate_hz}, {loop_rate_hz}")
        self._save = Path(save) if save is not None else None
        self._url = connect_url
        self._spawn = spawn
        self._max_rate_hz = max_rate_hz
        self._loop_rate_hz = loop_rate_hz
        self._send_interval_s = send_interval_s
        self._flush_timeout_s = flush_timeout_s
        if queue_samples is not None:
            self.queue_samples = queue_samples
        self._pending: list[SampleBlock] = []
        self._last_send = 0.0
        self._stride = 0
        self._loop_stride = 0
        self._rec: rr.RecordingStream | None = None

    @property
    def path(self) -> str | None:
        return str(self._save) if self._save is not None else None

    def _check_reachable(self, url: str) -> None:
        """The SDK only logs an unreachable server and drops the data: refuse it up front instead."""
        u = urllib.parse.urlparse(url.replace("rerun+", "", 1))
        host, port = u.hostname or "127.0.0.1", u.port or 9876
        try:
            socket.create_connection((host, port), timeout=2.0).close()
        except OSError as exc:
            raise ConnectionError(f"no Rerun viewer or server at {url} ({exc}); start one with `rerun`") from exc

    def open_run(self, info: RunInfo) -> None:
        if self._url is not None:
            self._check_reachable(self._url)
        self._info = info
        self._layout: SampleLayout = info.layout
        self._clock = RunClock(1.0 / info.sample_rate_hz if info.sample_rate_hz else 0.0)
        rec = rr.RecordingStream(APP_ID, recording_id=info.run_id)
        bp = blueprint()
        if self._save is not None:
            self._save.parent.mkdir(parents=True, exist_ok=True)
        if self._spawn:
            rec.spawn(connect=True, default_blueprint=bp)
            if self._save is not None:
                rec.set_sinks(rr.GrpcSink(DEFAULT_URL), rr.FileSink(str(self._save)), default_blueprint=bp)
        elif self._url is not None and self._save is not None:
            rec.set_sinks(rr.GrpcSink(self._url), rr.FileSink(str(self._save)), default_blueprint=bp)
        elif self._url is not None:
            rec.connect_grpc(self._url, default_blueprint=bp)
        else:
            assert self._save is not None
            rec.save(str(self._save), default_blueprint=bp)
        self._rec = rec
        rec.send_recording_name(f"{info.name} {info.run_id[:8]}")
        for f, label in _LABELS.items():
            rec.log(f"/position/{f}", rr.SeriesLines(names=label, colors=[_COLORS[f]]), static=True)
        rec.log("/error/e_um", rr.SeriesLines(names="e (µm)"), static=True)
        rec.log("/control/u_v", rr.SeriesLines(names="u (V)"), static=True)
        for n, f in zip(self._layout.theta_names, self._layout.theta_fields):
            rec.log(f"/theta/{f}", rr.SeriesLines(names=n), static=True)
        for n, f in zip(self._layout.term_names, self._layout.term_fields):
            rec.log(f"/terms/{f}", rr.SeriesLines(names=n), static=True)
        doc = {
            "name": info.name,
            "run_id": info.run_id,
            "software_version": info.software_version,
            "sample_rate_hz": info.sample_rate_hz,
            "bridge": info.bridge_info,
            "config": info.config,
            "model": info.model,
        }
        rec.log("/run", rr.TextDocument(json.dumps(doc, indent=1, default=str), media_type="text/plain"), static=True)
        if info.sample_rate_hz:
            self._set_strides(float(info.sample_rate_hz))
        self._last_send = time.monotonic()

    def _set_strides(self, rate_hz: float) -> None:
        self._stride = max(1, math.ceil(rate_hz / self._max_rate_hz - 1e-9))
        self._loop_stride = max(1, math.ceil(rate_hz / self._loop_rate_hz - 1e-9))

    def write_block(self, block: SampleBlock) -> None:
        self._pending.append(block)
        if time.monotonic() - self._last_send >= self._send_interval_s:
            self._send()

    def _send(self) -> None:
        self._last_send = time.monotonic()
        if not self._pending:
            return
        blocks, self._pending = self._pending, []
        rows = np.concatenate([b.rows for b in blocks]) if len(blocks) > 1 else blocks[0].rows
        if self._stride == 0:
            dt = (rows[-1, 0] - rows[0, 0]) / (len(rows) - 1) if len(rows) > 1 else 0.0
            if dt <= 0:
                self._pending = blocks  # wait for a second sample to know the rate
                return
            self._set_strides(1.0 / dt)
            self._clock.dt_s = self._clock.dt_s or dt
        rec = self._rec
        run_t = self._clock.map(rows[:, 0])  # the timeline never goes back, even if t_s restarts
        assert rec is not None
        first = blocks[0].first_index
        contiguous = all(b.first_index == a.first_index + a.n for a, b in zip(blocks, blocks[1:]))

        def kept(stride: int) -> slice | np.ndarray:
            """The rows whose run index is a multiple of ``stride``: a strided slice when the
            blocks follow each other (the usual case), else a mask built from the indices."""
            if contiguous:
                return slice((-first) % stride, None, stride)
            index = np.concatenate([np.arange(b.first_index, b.first_index + b.n) for b in blocks])
            return index % stride == 0

        keep = kept(self._stride)
        cols = np.ascontiguousarray(rows[keep].T)  # one copy: every series below is a contiguous row
        if cols.shape[1]:
            times = [rr.TimeColumn(TIMELINE, duration=run_t[keep])]

            def scalars(path: str, col: np.ndarray) -> None:
                rec.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=col))

            scalars("/position/y_um", cols[2])
            scalars("/position/yd_um", cols[4])
            if not np.isnan(cols[3]).all():
                scalars("/position/y_true_um", cols[3])
            scalars("/error/e_um", cols[2] - cols[4])
            scalars("/control/u_v", cols[1])
            scalars("/status/flags", cols[6])
            base = 7
            for k, f in enumerate(self._layout.term_fields):
                scalars(f"/terms/{f}", cols[base + k])
            base += len(self._layout.term_fields)
            for k, f in enumerate(self._layout.theta_fields):
                scalars(f"/theta/{f}", cols[base + k])
        lkeep = kept(self._loop_stride)
        lp = rows[lkeep]
        if len(lp):
            pts = np.column_stack([lp[:, 1], -lp[:, 2]])
            rec.send_columns(
                "/loop",
                indexes=[rr.TimeColumn(TIMELINE, duration=run_t[lkeep])],
                columns=rr.Points2D.columns(positions=pts, radii=np.full(len(lp), 0.02, dtype=np.float32)),
            )
        self._t_last = float(run_t[-1])

    def _text(self, t_s: float, text: str, level: str) -> None:
        rec = self._rec
        assert rec is not None
        rec.set_time(TIMELINE, duration=t_s)
        rec.log("/events", rr.TextLog(text, level=level))

    def write_event(self, event: Event) -> None:
        self._send()  # samples before the event are out first
        extra = f" {json.dumps(dict(event.fields), default=str)}" if event.fields else ""
        self._text(self._clock.at(event.t_s), f"[{event.kind}] {event.message}{extra}", _level(event.kind))

    def write_loss(self, first_index: int, count: int, reason: str) -> None:
        self._send()
        t = getattr(self, "_t_last", 0.0)
        self._text(t, f"[telemetry.loss] {count} samples not shown ({reason}) from index {first_index}", "WARN")

    def close_run(self, summary: RunSummary) -> None:
        rec = self._rec
        if rec is None:
            return
        self._send()
        if self._pending:  # a lone sample waits to learn the rate; none will come now
            self._stride = self._loop_stride = 1
            self._send()
        text = (
            f"[run.end] {summary.samples} samples, {summary.events} events, lost by sink "
            f"{summary.lost_by_sink}" + (f", sink errors {summary.sink_errors}" if summary.sink_errors else "")
        )
        self._text(getattr(self, "_t_last", 0.0), text, "WARN" if summary.lost or summary.sink_errors else "INFO")
        rec.flush(timeout_sec=self._flush_timeout_s)  # a viewer that went away must not hang the run's end
        rec.disconnect()
        self._rec = None

    def __del__(self) -> None:  # a sink dropped without close still ends its stream cleanly
        rec: Any = getattr(self, "_rec", None)
        if rec is not None:
            try:
                rec.disconnect()
            except Exception:
                pass
