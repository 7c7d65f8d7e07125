"""One publisher per process: procedures record runs, sinks drain them off the control loop.

The control loop calls :meth:`Recorder.sample` once per tick. That call only appends one tuple
to a Python list; every ``batch_size`` samples (or ``flush_interval_s`` of run time) the list is
handed, as one batch, to each sink's bounded queue. A worker thread per sink converts batches to
numpy blocks and writes them. The loop never takes a lock and never waits for a sink: when a
sink's queue already holds ``queue_samples`` samples, the batch is dropped *for that sink only*,
counted, and the sink is told about the gap so it can write the loss into its recording.
:meth:`Recorder.close` waits for the sinks to drain and returns a :class:`RunSummary` with the
loss per sink.

With ``Publisher(..., process=True)`` the sink workers run in a host process instead
(``python -m piezo_hil.telemetry._host``): each batch goes as float64 rows into a non-blocking pipe, so
the sinks' work never competes with the loop for the interpreter lock.
"""

from __future__ import annotations

import fcntl
import functools
import itertools
import math
import os
import pickle
import platform
import select
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

import piezo_hil
from piezo_hil.errors import ConfigError, DataError, LifecycleError
from piezo_hil.telemetry.schema import CORE_FIELDS, SampleLayout

_NAN = math.nan


# --- what sinks receive ---------------------------------------------------------------------
@dataclass(frozen=True)
class RunInfo:
    """Everything known about a run when it begins (stored as MCAP metadata/attachments)."""

    name: str
    run_id: str
    layout: SampleLayout
    started_unix_ns: int
    config: Mapping[str, Any] | None = None
    model: Mapping[str, Any] | None = None
    bridge_info: Mapping[str, Any] | None = None
    sample_rate_hz: float | None = None
    software_version: str = piezo_hil.__version__
    python_version: str = field(default_factory=platform.python_version)


@dataclass(frozen=True)
class SampleBlock:
    """Consecutive samples ``first_index .. first_index + n - 1`` of a run, as a (n, width) array.

    The array is shared by every sink of the run: read it, do not modify it.
    """

    first_index: int
    rows: np.ndarray

    @property
    def n(self) -> int:
        return int(self.rows.shape[0])


@dataclass(frozen=True)
class Event:
    """A discrete happening: phase change, fault, deadline miss, configuration change, loss."""

    t_s: float
    kind: str
    message: str
    fields: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RunSummary:
    """What :meth:`Recorder.close` returns. ``lost`` is the worst sink's count of lost samples."""

    name: str
    run_id: str
    samples: int
    events: int
    lost: int
    lost_by_sink: dict[str, int]
    sink_errors: dict[str, str]
    path: str | None
    duration_s: float


class Sink(Protocol):
    """A consumer of runs. Methods are called from the sink's own worker thread, in order."""

    name: str
    # optional: ``queue_samples`` (int) overrides the publisher's per-sink queue bound

    def open_run(self, info: RunInfo) -> None: ...
    def write_block(self, block: SampleBlock) -> None: ...
    def write_event(self, event: Event) -> None: ...
    def write_loss(self, first_index: int, count: int, reason: str) -> None: ...
    def close_run(self, summary: RunSummary) -> None: ...
    @property
    def path(self) -> str | None: ...


# --- the worker that drives one sink --------------------------------------------------------
@dataclass
class _Batch:
    first_index: int
    n: int
    rows: list[tuple[float, ...]] | np.ndarray
    array: np.ndarray | None = None  # the rows converted once, shared by every sink's worker


class _SinkWorker:
    """A bounded queue and a thread that feeds one sink. Counters are single-writer."""

    def __init__(self, sink: Sink, info: RunInfo, queue_samples: int, poll_s: float) -> None:
        self.sink = sink
        self.info = info
        self.capacity = queue_samples
        self.poll_s = poll_s
        self.q: deque[Any] = deque()
        self.pushed = 0  # samples queued (written by the producer only)
        self.consumed = 0  # samples taken (written by the worker only)
        self.dropped = 0  # samples refused at this queue (producer only)
        self.gap_lost = 0  # samples never seen: index gaps, whatever dropped them (worker only)
        self.failed_lost = 0  # samples not written because the sink raised (worker only)
        self.expected = 0  # next sample index the sink should see (worker only)
        self.error: str | None = None
        self.idle = threading.Event()
        self._stop = False
        self._width = info.layout.width
        self.thread = threading.Thread(target=self._run, name=f"telemetry-{sink.name}", daemon=True)

    # producer side (the control loop's thread)
    def offer(self, batch: _Batch) -> None:
        if self.pushed - self.consumed + batch.n > self.capacity:
            self.dropped += batch.n
            return
        self.pushed += batch.n
        self.q.append(batch)

    def offer_item(self, item: Any) -> None:
        self.q.append(item)

    # worker side
    def _run(self) -> None:
        self._call(self.sink.open_run, self.info)
        q = self.q
        while True:
            try:
                item = q.popleft()
            except IndexError:
                self.idle.set()
                if self._stop:
                    return
                time.sleep(self.poll_s)
                continue
            self.idle.clear()
            if isinstance(item, _Batch):
                self._block(item)
            elif isinstance(item, Event):
                self._call(self.sink.write_event, item)
            elif isinstance(item, _Sync):
                self._note_gap(item.next_index, "queue full")
                item.done.set()
            elif isinstance(item, RunSummary):
                self._call(self.sink.close_run, item)
                self._stop = True

    def _note_gap(self, first_index: int, reason: str) -> None:
        if first_index > self.expected:
            self.gap_lost += first_index - self.expected
            self._call(self.sink.write_loss, self.expected, first_index - self.expected, reason)
            self.expected = first_index

    def _block(self, b: _Batch) -> None:
        rows = b.array
        if rows is None:
            if isinstance(b.rows, np.ndarray):
                rows = b.rows
            else:
                rows = np.fromiter(itertools.chain.from_iterable(b.rows), np.float64, b.n * self._width)
            rows.flags.writeable = False  # shared by every sink: read only
            b.array = rows
        self.consumed += b.n
        self._note_gap(b.first_index, "queue full")
        self.expected = b.first_index + b.n
        if self.error is not None:
            self.failed_lost += b.n
            return
        if not self._call(self.sink.write_block, SampleBlock(b.first_index, rows.reshape(b.n, self._width))):
            self.failed_lost += b.n

    def _call(self, fn: Any, *args: Any) -> bool:
        if self.error is not None and fn is not self.sink.close_run:
            return False
        try:
            fn(*args)
            return True
        except Exception as exc:  # a sink failing must never stop the loop or the other sinks
            if self.error is None:
                self.error = f"{type(exc).__name__}: {exc}"
            return False

    @property
    def lost(self) -> int:
        """Samples this sink did not write (read after the worker has synced)."""
        return self.gap_lost + self.failed_lost


@dataclass
class _Sync:
    next_index: int
    done: threading.Event = field(default_factory=threading.Event)


def _finish_workers(
    workers: Sequence[_SinkWorker], info: RunInfo, samples: int, events: int, duration_s: float, timeout_s: float
) -> RunSummary:
    """Drain every worker, compute the loss per sink, hand the summary to the sinks, stop them."""
    syncs = []
    for w in workers:
        sy = _Sync(samples)
        w.offer_item(sy)
        syncs.append(sy)
    deadline = time.monotonic() + timeout_s
    for w, sy in zip(workers, syncs):
        if not sy.done.wait(max(0.0, deadline - time.monotonic())):
            w.error = w.error or f"sink did not drain within {timeout_s} s"
            w.failed_lost = max(w.failed_lost, samples - w.consumed)
    summary = RunSummary(
        name=info.name,
        run_id=info.run_id,
        samples=samples,
        events=events,
        lost=max((w.lost for w in workers), default=0),
        lost_by_sink={w.sink.name: w.lost for w in workers},
        sink_errors={w.sink.name: w.error for w in workers if w.error},
        path=next((w.sink.path for w in workers if w.sink.path), None),
        duration_s=duration_s,
    )
    for w in workers:
        w.offer_item(summary)
    for w in workers:
        w.thread.join(max(0.0, deadline - time.monotonic()))
    return summary


def _start_workers(sinks: Sequence[Sink], info: RunInfo, queue_samples: int, poll_s: float) -> list[_SinkWorker]:
    workers = [_SinkWorker(s, info, int(getattr(s, "queue_samples", None) or queue_samples), poll_s) for s in sinks]
    for w in workers:
        w.thread.start()
    return workers


# --- what procedures hold -------------------------------------------------------------------
class Recorder:
    """One run being recorded. Get it from :meth:`Publisher.begin_run`."""

    def __init__(
        self,
        info: RunInfo,
        sinks: Sequence[Sink],
        *,
        batch_size: int,
        flush_interval_s: float,
        queue_samples: int,
        poll_s: float,
        host: _HostLink | None = None,
    ) -> None:
        self.info = info
        self._layout = info.layout
        self._nterms = len(info.layout.term_names)
        self._ntheta = len(info.layout.theta_names)
        self._batch_size = batch_size
        self._flush_interval_s = flush_interval_s
        self._rows: list[tuple[float, ...]] = []
        self._next_index = 0
        self._t_next_box = [-math.inf]  # when the next time-based handoff is due (run time, s)
        self.sample = self._make_sample()  # type: ignore[method-assign]
        self._t_last = 0.0
        self._events = 0
        self._closed = False
        self._t0_wall = time.monotonic()
        self._workers: list[Any]
        if host is not None:  # the sinks live in the host process
            host.begin(info)
            self._workers = [host]
            self._finish = host.finish
        else:
            workers = _start_workers(sinks, info, queue_samples, poll_s)
            self._workers = workers
            self._finish = functools.partial(_finish_workers, workers, info)

    # -- the hot path --------------------------------------------------------------------------
    def sample(
        self,
        t_s: float,
        u_v: float,
        y_um: float,
        y_true_um: float | None,
        yd_um: float,
        yd_dot_um_s: float,
        terms: Mapping[str, float] | Sequence[float] = (),
        theta: Sequence[float] = (),
        flags: int = 0,
    ) -> None:
        """Record one tick (µm, V, s). Replaced per instance by the fast path of :meth:`_make_sample`."""
        self.sample(t_s, u_v, y_um, y_true_um, yd_um, yd_dot_um_s, terms, theta, flags)

    def _make_sample(self) -> Any:
        """The per-tick path: one tuple appended to a list; everything it needs is a local.

        It is made once per run, so a procedure may keep ``sample = rec.sample`` before the first
        call. The first call checks ``terms`` and ``theta`` against the names and notes their
        kinds (a mapping's values are taken; a numpy ``theta`` is copied with ``tolist()``, which
        also gives plain floats); after :meth:`close` every call raises.
        """
        rows = self._rows
        append = rows.append
        limit = self._batch_size
        t_next = self._t_next_box
        handoff = self._handoff
        nan = _NAN
        state = 0  # 0: first call not seen, 1: recording, 2: closed
        mapping = array = False

        def first(terms: Any, theta: Any) -> None:
            nonlocal state, mapping, array
            if self._closed:
                state = 2
            if state == 2:
                raise LifecycleError(f"run {self.info.name!r} is closed; begin a new run to record more")
            self._check_first(terms, theta)
            mapping, array = isinstance(terms, Mapping), isinstance(theta, np.ndarray)
            state = 1

        def sample(t_s: float, u_v: float, y_um: float, y_true_um: float | None, yd_um: float,
                   yd_dot_um_s: float, terms: Any = (), theta: Any = (), flags: int = 0) -> None:
            if state != 1:
                first(terms, theta)
            append((t_s, u_v, y_um, nan if y_true_um is None else y_true_um, yd_um, yd_dot_um_s, flags,
                    *(terms.values() if mapping else terms), *(theta.tolist() if array else theta)))
            if len(rows) >= limit or t_s >= t_next[0]:
                handoff(t_s)

        def close() -> None:
            nonlocal state
            state = 2

        self._close_sample = close
        return sample

    def _check_first(self, terms: Any, theta: Any) -> None:
        if self._closed:
            raise LifecycleError(f"run {self.info.name!r} is closed; begin a new run to record more")
        names = self._layout.term_names
        if isinstance(terms, Mapping):
            if tuple(terms) != names:
                raise DataError(f"terms keys {list(terms)} do not match term_names {list(names)} (same order)")
        elif len(terms) != len(names):
            raise DataError(f"{len(terms)} terms given, term_names has {len(names)}")
        if len(theta) != self._ntheta:
            raise DataError(f"{len(theta)} theta values given, theta_names has {self._ntheta}")

    def _handoff(self, t_s: float | None) -> None:
        """Give the pending samples to the sinks; ``t_s`` (the latest time) restarts the flush clock."""
        rows = self._rows.copy()  # the list itself stays: the fast path holds its append
        self._rows.clear()
        if t_s is not None:
            self._t_next_box[0] = t_s + self._flush_interval_s
        n = len(rows)
        if n == 0:
            return
        self._t_last = rows[-1][0]
        width = self._layout.width
        if len(rows[0]) != width or len(rows[-1]) != width:
            bad = rows[0] if len(rows[0]) != width else rows[-1]
            raise DataError(
                f"a sample has {len(bad)} values, the run's layout has {width} "
                f"({len(CORE_FIELDS)} core + terms + theta): terms/theta changed length mid-run"
            )
        batch = _Batch(self._next_index, n, rows)
        self._next_index += n
        for w in self._workers:
            w.offer(batch)

    # -- open loop, events, close -----------------------------------------------------------------
    def block(
        self,
        t_s: np.ndarray,
        u_v: np.ndarray,
        y_um: np.ndarray,
        y_true_um: np.ndarray | None = None,
        yd_um: np.ndarray | None = None,
        yd_dot_um_s: np.ndarray | None = None,
        terms: Mapping[str, np.ndarray] | None = None,
        theta: Mapping[str, np.ndarray] | np.ndarray | None = None,
        flags: np.ndarray | None = None,
    ) -> None:
        """Record an open-loop block of samples given as arrays (missing columns are NaN / 0)."""
        if self._closed:
            raise LifecycleError(f"run {self.info.name!r} is closed; begin a new run to record more")
        t = np.asarray(t_s, dtype=np.float64)
        n = t.shape[0]
        lay = self._layout
        mat = np.full((n, lay.width), np.nan)

        def put(col: int, v: Any, what: str) -> None:
            a = np.asarray(v, dtype=np.float64)
            if a.shape != (n,):
                raise DataError(f"block column {what} has shape {a.shape}, expected ({n},) like t_s")
            mat[:, col] = a

        put(0, t, "t_s")
        put(1, u_v, "u_v")
        put(2, y_um, "y_um")
        for col, v, what in ((3, y_true_um, "y_true_um"), (4, yd_um, "yd_um"), (5, yd_dot_um_s, "yd_dot_um_s")):
            if v is not None:
                put(col, v, what)
        mat[:, 6] = 0.0 if flags is None else np.asarray(flags, dtype=np.float64)
        base = len(CORE_FIELDS)
        if terms is not None:
            for k, name in enumerate(lay.term_names):
                if name in terms:
                    put(base + k, terms[name], f"term {name!r}")
        if theta is not None:
            base2 = base + len(lay.term_names)
            if isinstance(theta, Mapping):
                for k, name in enumerate(lay.theta_names):
                    if name in theta:
                        put(base2 + k, theta[name], f"theta {name!r}")
            else:
                th = np.asarray(theta, dtype=np.float64)
                if th.shape != (n, len(lay.theta_names)):
                    raise DataError(f"theta block has shape {th.shape}, expected ({n}, {len(lay.theta_names)})")
                mat[:, base2 : base2 + th.shape[1]] = th
        self._handoff(None)  # keep order: pending samples first
        mat.flags.writeable = False
        step = self._batch_size
        for i in range(0, n, step):  # the array goes as it is: no per-sample Python objects
            part = mat[i : i + step]
            batch = _Batch(self._next_index, part.shape[0], part, part)
            self._next_index += batch.n
            self._t_last = float(part[-1, 0])
            for w in self._workers:
                w.offer(batch)

    def event(self, kind: str, message: str, **fields: Any) -> None:
        """Record an event at the time of the latest sample (or ``t_s=`` given as a field)."""
        if self._closed:
            raise LifecycleError(f"run {self.info.name!r} is closed; cannot record event {kind!r}")
        t_s = float(fields.pop("t_s", self._rows[-1][0] if self._rows else self._t_last))
        self._handoff(None)
        ev = Event(t_s=t_s, kind=str(kind), message=str(message), fields=fields)
        self._events += 1
        for w in self._workers:
            w.offer_item(ev)

    @property
    def samples(self) -> int:
        """Samples recorded so far (handed off or pending)."""
        return self._next_index + len(self._rows)

    def close(self, timeout_s: float = 120.0) -> RunSummary:
        """Drain every sink, write the summary into the recordings, stop the workers."""
        if self._closed:
            raise LifecycleError(f"run {self.info.name!r} is already closed")
        self._handoff(None)
        self._closed = True
        self._close_sample()
        return self._finish(self._next_index, self._events, time.monotonic() - self._t0_wall, timeout_s)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        if not self._closed:
            self.close()


class NullRecorder:
    """Same methods as :class:`Recorder`; records nothing. Procedures default to it."""

    samples = 0

    def sample(self, *args: Any, **kwargs: Any) -> None:
        pass

    def block(self, *args: Any, **kwargs: Any) -> None:
        pass

    def event(self, kind: str, message: str, **fields: Any) -> None:
        pass

    def close(self, timeout_s: float = 0.0) -> RunSummary:
        return RunSummary("", "", 0, 0, 0, {}, {}, None, 0.0)

    def __enter__(self) -> NullRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


class SinkFactory(Protocol):
    """Makes a fresh sink for each run (an MCAP sink writes one file per run)."""

    def __call__(self) -> Sink: ...


class Publisher:
    """Begins runs and gives each its sinks.

    ``sinks`` are factories (a sink class with its options bound, e.g.
    ``functools.partial(McapSink, "runs/")``), called once per run.
    """

    def __init__(
        self,
        sinks: Sequence[SinkFactory] = (),
        *,
        batch_size: int = 1024,
        flush_interval_s: float = 0.05,
        queue_samples: int = 1 << 20,
        poll_s: float = 0.005,
        process: bool = False,
        queue_bytes: int = 64 << 20,
    ) -> None:
        if batch_size < 1:
            raise DataError(f"batch_size must be >= 1, got {batch_size}")
        if queue_samples < batch_size:
            raise DataError(f"queue_samples ({queue_samples}) must be >= batch_size ({batch_size})")
        self._factories = list(sinks)
        self._opts = dict(
            batch_size=batch_size, flush_interval_s=flush_interval_s, queue_samples=queue_samples, poll_s=poll_s
        )
        self._host: _HostLink | None = None
        if process:
            self._host = _HostLink(self._factories, queue_samples, poll_s, queue_bytes)

    def close(self) -> None:
        """Stop the sink-host process (``process=True``); thread-mode publishers hold nothing."""
        if self._host is not None:
            self._host.shutdown()
            self._host = None

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def begin_run(
        self,
        name: str,
        *,
        config: Mapping[str, Any] | None = None,
        model: Mapping[str, Any] | None = None,
        bridge_info: Mapping[str, Any] | None = None,
        term_names: Sequence[str] = (),
        theta_names: Sequence[str] = (),
        sample_rate_hz: float | None = None,
    ) -> Recorder:
        """Start recording a run; every sink factory makes a fresh sink for it."""
        info = RunInfo(
            name=name,
            run_id=uuid.uuid4().hex,
            layout=SampleLayout(tuple(term_names), tuple(theta_names)),
            started_unix_ns=time.time_ns(),
            config=config,
            model=model,
            bridge_info=bridge_info,
            sample_rate_hz=sample_rate_hz,
        )
        if self._host is not None:
            if self._host.error is not None:
                raise LifecycleError(f"cannot begin run {name!r}: {self._host.error}")
            return Recorder(info, [], host=self._host, **self._opts)  # type: ignore[arg-type]
        sinks = [f() for f in self._factories]
        return Recorder(info, sinks, **self._opts)  # type: ignore[arg-type]


# --- sinks in their own process -------------------------------------------------------------
# Frames on the data pipe: uint32 length, one kind byte, payload.
#   b"N": <QI first_index, n> + n rows of float64
#   b"P": a pickled control object: first (factories, queue_samples, poll_s), then
#         ("begin", RunInfo), Event, ("close", samples, events, duration_s, timeout_s), ("quit",)
_F_ROWS, _F_PICKLE = b"N", b"P"
_F_SETPIPE_SZ = 1031  # fcntl command (Linux)


def _frame(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<I", len(payload)) + kind + payload


class _HostLink:
    """The loop side of a sink-host process: frames written without blocking, bounded in bytes.

    Batches that do not fit in ``queue_bytes`` are dropped (the host's sinks see the gap and
    count and record it); control frames and events are always kept.
    """

    def __init__(self, factories: Sequence[SinkFactory], queue_samples: int, poll_s: float, queue_bytes: int) -> None:
        try:
            blob = pickle.dumps(list(factories))
        except Exception as exc:
            raise ConfigError(
                f"process=True needs picklable sink factories (e.g. functools.partial(McapSink, dir)): {exc}"
            ) from exc
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "piezo_hil.telemetry._host"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            bufsize=0,
        )
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._fd = self.proc.stdin.fileno()
        self._back_fd = self.proc.stdout.fileno()
        try:
            fcntl.fcntl(self._fd, _F_SETPIPE_SZ, 1 << 20)
        except OSError:
            pass
        self._cap = queue_bytes
        self._pending: deque[memoryview] = deque()
        self._pending_bytes = 0
        self.error: str | None = None
        self.offer_item((blob, queue_samples, poll_s))
        os.set_blocking(self._fd, False)
        self._drain(10.0)
        if self._recv(60.0) != "ready":
            self.proc.kill()
            raise LifecycleError(f"telemetry host process did not start: {self.error or 'no answer in 60 s'}")

    def _recv(self, timeout_s: float) -> Any:
        """One pickled reply from the host (None on timeout or if it died)."""
        deadline = time.monotonic() + timeout_s
        buf = b""
        need = 4
        while len(buf) < need:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._back_fd], [], [], left)[0]:
                return None
            chunk = os.read(self._back_fd, need - len(buf))
            if not chunk:
                self.error = self.error or f"telemetry host process exited (code {self.proc.poll()})"
                return None
            buf += chunk
            if need == 4 and len(buf) == 4:
                need = 4 + struct.unpack("<I", buf)[0]
        return pickle.loads(buf[4:])

    # called from the loop's thread
    def offer(self, batch: _Batch) -> None:
        # one C pass over the rows. Pickling the list is ~20 % cheaper for plain floats but ~15x
        # dearer when values are numpy scalars (a y_d taken from an array); marshal turns those
        # into bytes. np.fromiter takes both at the same cost.
        arr = batch.array
        if arr is None:
            arr = np.fromiter(itertools.chain.from_iterable(batch.rows), np.float64)
        frame = _frame(_F_ROWS, struct.pack("<QI", batch.first_index, batch.n) + arr.tobytes())
        if self._pending_bytes + len(frame) > self._cap:
            return  # dropped: the host sees the index gap, counts and records it
        self._push(frame)

    def offer_item(self, item: Any) -> None:
        self._push(_frame(_F_PICKLE, pickle.dumps(item)))

    def _push(self, frame: bytes) -> None:
        if self.error is not None:
            return
        self._pending.append(memoryview(frame))
        self._pending_bytes += len(frame)
        self._pump()

    def _pump(self) -> None:
        while self._pending:
            mv = self._pending[0]
            try:
                k = os.write(self._fd, mv)
            except BlockingIOError:
                return
            except OSError as exc:
                self.error = f"telemetry host process is gone ({exc})"
                self._pending.clear()
                self._pending_bytes = 0
                return
            self._pending_bytes -= k
            if k == len(mv):
                self._pending.popleft()
            else:
                self._pending[0] = mv[k:]

    def _drain(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self._pending and self.error is None and time.monotonic() < deadline:
            self._pump()
            if self._pending:
                select.select([], [self._fd], [], 0.05)

    # run boundaries (not on the hot path)
    def begin(self, info: RunInfo) -> None:
        self._info = info
        self.offer_item(("begin", info))

    def finish(self, samples: int, events: int, duration_s: float, timeout_s: float) -> RunSummary:
        self.offer_item(("close", samples, events, duration_s, timeout_s))
        self._drain(timeout_s)
        reply = self._recv(timeout_s + 5.0) if self.error is None else None
        if isinstance(reply, RunSummary):
            return reply
        err = self.error or f"telemetry host process did not answer within {timeout_s} s"
        return RunSummary(self._info.name, self._info.run_id, samples, events, samples, {"host": samples},
                          {"host": err}, None, duration_s)

    def shutdown(self, timeout_s: float = 10.0) -> None:
        if self.proc.poll() is None:
            self.offer_item(("quit",))
            self._drain(timeout_s)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()


def _host_main() -> None:
    """The sink-host process (``python -m piezo_hil.telemetry._host``): frames on stdin, replies on stdout."""
    back = os.dup(1)
    os.dup2(2, 1)  # anything a sink prints goes to stderr, not into the reply channel
    fd = 0

    def reply(obj: Any) -> None:
        data = memoryview(struct.pack("<I", len(pickle.dumps(obj))) + pickle.dumps(obj))
        while data:
            data = data[os.write(back, data) :]

    factories: list[Any] = []
    queue_samples, poll_s = 1 << 20, 0.005
    started = False
    buf = bytearray()
    workers: list[_SinkWorker] | None = None
    info: RunInfo | None = None
    width = 0
    last_index = 0
    while True:
        data = os.read(fd, 1 << 20)
        if not data:  # the loop's process went away: finish an open run so its file is complete
            if workers is not None and info is not None:
                _finish_workers(workers, info, last_index, 0, 0.0, 60.0)
            return
        buf += data
        off = 0
        while len(buf) - off >= 5:
            (n,) = struct.unpack_from("<I", buf, off)
            if len(buf) - off < 5 + n:
                break
            kind = buf[off + 4 : off + 5]
            payload = bytes(buf[off + 5 : off + 5 + n])
            off += 5 + n
            if kind == _F_ROWS and workers is not None:
                first, cnt = struct.unpack_from("<QI", payload)
                arr = np.frombuffer(payload, np.float64, offset=12).reshape(cnt, width)
                arr.flags.writeable = False
                batch = _Batch(first, cnt, arr, arr)
            elif kind == _F_PICKLE:
                obj = pickle.loads(payload)
                if not started:
                    blob, queue_samples, poll_s = obj
                    factories = pickle.loads(blob)
                    started = True
                    reply("ready")
                elif isinstance(obj, Event):
                    for w in workers or ():
                        w.offer_item(obj)
                elif obj[0] == "begin":
                    info = obj[1]
                    width = info.layout.width
                    workers = _start_workers([f() for f in factories], info, queue_samples, poll_s)
                    last_index = 0
                elif obj[0] == "close" and workers is not None and info is not None:
                    _, samples, events, duration_s, timeout_s = obj
                    reply(_finish_workers(workers, info, samples, events, duration_s, timeout_s))
                    workers, info = None, None
                elif obj[0] == "quit":
                    return
                continue
            else:
                continue
            last_index = batch.first_index + batch.n
            for w in workers:
                w.offer(batch)
        del buf[:off]
