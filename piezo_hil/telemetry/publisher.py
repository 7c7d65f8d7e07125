"""One publisher per process: procedures record runs, sinks drain them off the control loop.

The control loop calls :meth:`Recorder.sample` once per tick. That call packs the tick's values
as float64 straight into a preallocated block (one ``struct.pack_into``: no per-sample object
survives the call, and nothing is left to convert later). Every ``batch_size`` samples (or
``flush_interval_s`` of run time) the filled part of the block is handed over, as one read-only
numpy view, to each sink's bounded queue; a worker thread per sink, asleep in a blocking queue
until then, writes it. The loop never takes a lock and never waits for a sink: when a sink's
queue already holds ``queue_samples`` samples, the batch is dropped *for that sink only*,
counted, and the sink is told about the gap so it can write the loss into its recording.
:meth:`Recorder.close` waits for the sinks to drain and returns a :class:`RunSummary` with the
loss per sink.

With ``Publisher(..., process=True)`` the sink workers run in a host process instead
(``python -m piezo_hil.telemetry._host``): the blocks the loop packs into are slots of a ring in
shared memory, and each hand-over is a 25-byte frame (index, count, ring position) on a
non-blocking pipe. The host copies the rows out and marks the slot free; when the ring is full
the loop packs into a scratch block and the samples count as lost. The sinks' work then never
competes with the loop for the interpreter lock, and the loop's cost is the pack alone.
"""

from __future__ import annotations

import fcntl
import functools
import math
import mmap
import os
import pickle
import platform
import queue
import select
import struct
import subprocess
import sys
import tempfile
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
_BUFFER_ROWS = 1 << 13  # rows per preallocated block in thread mode (≈1 MB at 15 fields)
_F64 = struct.Struct("<d")
_U64 = struct.Struct("<Q")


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
    rows: np.ndarray  # (n, width) float64, read only, shared by every sink's worker


class _SinkWorker:
    """A bounded queue and a thread that feeds one sink. Counters are single-writer.

    The thread sleeps in ``SimpleQueue.get`` (the interpreter lock released) until the loop
    hands something over, so an idle sink costs the loop nothing.
    """

    def __init__(self, sink: Sink, info: RunInfo, queue_samples: int, poll_s: float) -> None:
        self.sink = sink
        self.info = info
        self.capacity = queue_samples
        self.q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.pushed = 0  # samples queued (written by the producer only)
        self.consumed = 0  # samples taken (written by the worker only)
        self.dropped = 0  # samples refused at this queue (producer only)
        self.gap_lost = 0  # samples never seen: index gaps, whatever dropped them (worker only)
        self.failed_lost = 0  # samples not written because the sink raised (worker only)
        self.expected = 0  # next sample index the sink should see (worker only)
        self.error: str | None = None
        self.thread = threading.Thread(target=self._run, name=f"telemetry-{sink.name}", daemon=True)

    # producer side (the control loop's thread)
    def offer(self, batch: _Batch, wait_s: float = 0.0) -> None:
        """Queue a batch, or drop it (counted) if the queue is full. ``wait_s`` > 0 (open-loop
        blocks, never the per-tick path) waits that long for room before dropping."""
        if self.pushed - self.consumed + batch.n > self.capacity:
            deadline = time.monotonic() + wait_s
            while self.pushed - self.consumed + batch.n > self.capacity:
                if time.monotonic() >= deadline or not self.thread.is_alive():
                    self.dropped += batch.n
                    return
                time.sleep(0.002)
        self.pushed += batch.n
        self.q.put(batch)

    def offer_item(self, item: Any) -> None:
        self.q.put(item)

    # worker side
    def _run(self) -> None:
        self._call(self.sink.open_run, self.info)
        get = self.q.get
        while True:
            item = get()
            if isinstance(item, _Batch):
                self._block(item)
            elif isinstance(item, Event):
                self._call(self.sink.write_event, item)
            elif isinstance(item, _Sync):
                self._note_gap(item.next_index, "queue full")
                item.done.set()
            elif isinstance(item, RunSummary):
                self._call(self.sink.close_run, item)
                return

    def _note_gap(self, first_index: int, reason: str) -> None:
        if first_index > self.expected:
            self.gap_lost += first_index - self.expected
            self._call(self.sink.write_loss, self.expected, first_index - self.expected, reason)
            self.expected = first_index

    def _block(self, b: _Batch) -> None:
        self.consumed += b.n
        self._note_gap(b.first_index, "queue full")
        self.expected = b.first_index + b.n
        if self.error is not None:
            self.failed_lost += b.n
            return
        if not self._call(self.sink.write_block, SampleBlock(b.first_index, b.rows)):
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


# --- where the loop packs its samples -------------------------------------------------------
class _Store(Protocol):
    """Where a recorder packs rows: ``claim`` a writable region, ``commit`` its filled part."""

    def claim(self, rows: int) -> tuple[Any, int, int]: ...
    def commit(self, first_index: int, buf: Any, start: int, n: int) -> None: ...
    def commit_array(self, first_index: int, rows: np.ndarray, wait_s: float = 0.0) -> None: ...
    def offer_item(self, item: Any) -> None: ...


class _LocalBlocks:
    """Thread mode: rows are packed into float64 buffers of ``rows_per_buffer`` rows; each
    committed part goes to every worker as a read-only numpy view (no copy). A buffer is written
    again only once no view of it is left (its reference count says so): a few buffers cycle,
    their pages stay mapped and warm, and a sink may keep a block as long as it likes."""

    _POOL = 4

    def __init__(self, workers: Sequence[_SinkWorker], width: int, rows_per_buffer: int) -> None:
        self._workers = list(workers)
        self._width = width
        self._rb = width * 8
        self._rows = rows_per_buffer
        self._cap = rows_per_buffer * self._rb
        self._pool: list[np.ndarray] = []
        self._buf = self._fresh()
        self._pos = 0

    def _fresh(self) -> np.ndarray:
        for b in self._pool:
            if sys.getrefcount(b) <= 3:  # the pool, this loop and the call: no view, no claim left
                return b
        b = np.empty(self._rows * self._width, np.float64)
        if len(self._pool) < self._POOL:
            self._pool.append(b)
        return b

    def claim(self, rows: int) -> tuple[Any, int, int]:
        if self._pos + self._rb > self._cap:
            self._buf, self._pos = self._fresh(), 0
        return self._buf, self._pos, min(self._cap, self._pos + rows * self._rb)

    def commit(self, first_index: int, buf: Any, start: int, n: int) -> None:
        self._pos = start + n * self._rb
        a = start // 8
        self.commit_array(first_index, buf[a : a + n * self._width].reshape(n, self._width))

    def commit_array(self, first_index: int, rows: np.ndarray, wait_s: float = 0.0) -> None:
        rows.flags.writeable = False  # shared by every sink: read only
        batch = _Batch(first_index, int(rows.shape[0]), rows)
        for w in self._workers:
            w.offer(batch, wait_s)

    def offer_item(self, item: Any) -> None:
        for w in self._workers:
            w.offer_item(item)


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
        block_wait_s: float = 30.0,
        host: _HostLink | None = None,
    ) -> None:
        self.info = info
        self._block_wait_s = block_wait_s
        self._layout = info.layout
        self._ntheta = len(info.layout.theta_names)
        self._batch_size = batch_size
        self._flush_interval_s = flush_interval_s
        self._events = 0
        self._closed = False
        self._t0_wall = time.monotonic()
        self._store: _Store
        if host is not None:  # the sinks live in the host process
            host.begin(info)
            self._store = host
            self._finish = host.finish
        else:
            workers = _start_workers(sinks, info, queue_samples, poll_s)
            self._store = _LocalBlocks(workers, info.layout.width, max(batch_size, _BUFFER_ROWS))
            self._finish = functools.partial(_finish_workers, workers, info)
        self.sample = self._make_sample()  # type: ignore[method-assign]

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
        """The per-tick path: one ``pack_into`` of the values into the claimed block; all it needs is a local.

        It is made once per run, so a procedure may keep ``sample = rec.sample`` before the first
        call. The first call checks ``terms`` and ``theta`` against the names and notes whether
        ``terms`` is a mapping (its values are taken, in order); after :meth:`close` every call
        raises. Values are copied as they are packed, so a controller may update its terms or
        θ̂ in place. A value that is not a number, or a count of terms/θ̂ that changed, raises
        ``DataError`` at that call and records nothing of it.
        """
        lay = self._layout
        width = lay.width
        rb = width * 8
        pack = struct.Struct(f"<{width}d").pack_into
        t_of = _F64.unpack_from
        store = self._store
        claim, commit = store.claim, store.commit
        limit = self._batch_size
        interval = self._flush_interval_s
        nan = _NAN
        buf, off, lim = claim(limit)
        seg = off  # where the part not yet handed over starts
        t_next = -math.inf  # when the next time-based hand-over is due (run time, s)
        next_index = 0
        t_last = 0.0
        state = 0  # 0: first call not seen, 1: recording, 2: closed
        mapping = False

        def first(terms: Any, theta: Any) -> None:
            nonlocal state, mapping
            if self._closed:
                state = 2
            if state == 2:
                raise LifecycleError(f"run {self.info.name!r} is closed; begin a new run to record more")
            self._check_first(terms, theta)
            mapping = isinstance(terms, Mapping)
            state = 1

        def sample(t_s: float, u_v: float, y_um: float, y_true_um: float | None, yd_um: float,
                   yd_dot_um_s: float, terms: Any = (), theta: Any = (), flags: int = 0) -> None:
            nonlocal off
            if state != 1:
                first(terms, theta)
            try:
                pack(buf, off, t_s, u_v, y_um, nan if y_true_um is None else y_true_um, yd_um, yd_dot_um_s, flags,
                     *(terms.values() if mapping else terms), *theta)
            except (struct.error, TypeError, ValueError) as exc:  # costs nothing until raised
                raise self._bad_sample(exc, terms, theta) from None
            off += rb
            if off >= lim or t_s >= t_next:
                handoff(t_s)

        def handoff(t_s: float | None) -> None:
            """Hand the packed part over; ``t_s`` (the latest time) restarts the flush clock."""
            nonlocal buf, off, lim, seg, t_next, next_index, t_last
            if t_s is not None:
                t_next = t_s + interval
            n = (off - seg) // rb
            if n:
                t_last = t_of(buf, off - rb)[0]
                commit(next_index, buf, seg, n)
                next_index += n
            buf, off, lim = claim(limit)
            seg = off

        def take(n: int, t_end_s: float) -> int:
            """Indices for ``n`` rows handed over by :meth:`block` (after a hand-over)."""
            nonlocal next_index, t_last
            first_index, next_index, t_last = next_index, next_index + n, t_end_s
            return first_index

        def reclaim() -> None:
            """Claim a fresh region: the store's position moved past the one claimed."""
            nonlocal buf, off, lim, seg
            buf, off, lim = claim(limit)
            seg = off

        def latest_t() -> float:
            return t_of(buf, off - rb)[0] if off > seg else t_last

        def count() -> int:
            return next_index + (off - seg) // rb

        def close() -> None:
            nonlocal state
            state = 2

        self._handoff, self._take, self._reclaim = handoff, take, reclaim
        self._latest_t, self._count, self._close_sample = latest_t, count, close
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

    def _bad_sample(self, exc: Exception, terms: Any, theta: Any) -> DataError:
        lay = self._layout
        try:
            nt, nth = len(terms), len(theta)
        except TypeError:
            nt = nth = -1
        if (nt, nth) != (len(lay.term_names), len(lay.theta_names)):
            return DataError(
                f"a sample has {len(CORE_FIELDS)} + {nt} terms + {nth} theta values, the run's layout has "
                f"{lay.width} ({len(CORE_FIELDS)} core + {len(lay.term_names)} terms + {len(lay.theta_names)} "
                f"theta): terms/theta changed length mid-run"
            )
        return DataError(f"a sample value is not a number ({exc}); the sample was not recorded")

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
        if n == 0:
            return
        self._handoff(None)  # keep order: pending samples first
        step = self._batch_size
        first_index = self._take(n, float(mat[-1, 0]))
        for i in range(0, n, step):  # the array goes as it is: no per-sample Python objects
            self._store.commit_array(first_index + i, mat[i : i + step], self._block_wait_s)
        self._reclaim()

    def event(self, kind: str, message: str, **fields: Any) -> None:
        """Record an event at the time of the latest sample (or ``t_s=`` given as a field)."""
        if self._closed:
            raise LifecycleError(f"run {self.info.name!r} is closed; cannot record event {kind!r}")
        t_s = float(fields.pop("t_s", self._latest_t()))
        self._handoff(None)
        ev = Event(t_s=t_s, kind=str(kind), message=str(message), fields=fields)
        self._events += 1
        self._store.offer_item(ev)

    @property
    def samples(self) -> int:
        """Samples recorded so far (handed off or pending)."""
        return self._count()

    def close(self, timeout_s: float = 120.0) -> RunSummary:
        """Drain every sink, write the summary into the recordings, stop the workers."""
        if self._closed:
            raise LifecycleError(f"run {self.info.name!r} is already closed")
        self._handoff(None)
        self._closed = True
        self._close_sample()
        return self._finish(self._count(), self._events, time.monotonic() - self._t0_wall, timeout_s)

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
        batch_size: int = 8192,
        flush_interval_s: float = 0.1,
        queue_samples: int = 1 << 20,
        poll_s: float = 0.005,
        process: bool = False,
        queue_bytes: int = 64 << 20,
        block_wait_s: float = 30.0,
    ) -> None:
        if batch_size < 1:
            raise DataError(f"batch_size must be >= 1, got {batch_size}")
        if queue_samples < batch_size:
            raise DataError(f"queue_samples ({queue_samples}) must be >= batch_size ({batch_size})")
        self._factories = list(sinks)
        self._opts = dict(
            batch_size=batch_size, flush_interval_s=flush_interval_s, queue_samples=queue_samples, poll_s=poll_s,
            block_wait_s=block_wait_s,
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
# Samples travel through a ring in shared memory (a file in /dev/shm, unlinked once both sides
# have mapped it): a 64-byte header whose first uint64 is the ring position up to which the host
# has copied rows out (written by the host only), then ``size`` bytes of rows. Positions are
# virtual (they only grow; the byte is at position % size); a slot never wraps around the end.
# Frames on the data pipe: uint32 length, one kind byte, payload.
#   b"R": <QIQ first_index, n, ring position> : n rows of the current run at that position
#   b"B": <QIQd first_index, n, ring position, wait_s> : the same for an open-loop block, which
#         the host queues for its sinks waiting up to wait_s for room (rows of b"R" never wait)
#   b"P": a pickled control object: first (factories, queue_samples, poll_s, ring path, ring size),
#         then ("begin", RunInfo), Event, ("close", samples, events, duration_s, timeout_s), ("quit",)
_F_RING, _F_BLOCK, _F_PICKLE = b"R", b"B", b"P"
_RING_REF = struct.Struct("<QIQ")
_BLOCK_REF = struct.Struct("<QIQd")
_RING_HDR = 64
_F_SETPIPE_SZ = 1031  # fcntl command (Linux)


def _frame(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<I", len(payload)) + kind + payload


def _ring_file(size: int) -> tuple[str, mmap.mmap]:
    """A new shared-memory file of ``_RING_HDR + size`` bytes, its space reserved, and its mapping."""
    dirs = [d for d in ("/dev/shm",) if os.path.isdir(d)] + [tempfile.gettempdir()]
    last: OSError | None = None
    for d in dirs:
        path = os.path.join(d, f"piezo-hil-telemetry-{os.getpid()}-{uuid.uuid4().hex[:12]}")
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as exc:
            last = exc
            continue
        try:
            os.posix_fallocate(fd, 0, _RING_HDR + size)  # no SIGBUS later on a full tmpfs
            return path, mmap.mmap(fd, _RING_HDR + size)
        except OSError as exc:
            last = exc
            os.unlink(path)
        finally:
            os.close(fd)
    raise LifecycleError(f"no shared memory for the telemetry ring ({size} bytes): {last}")


class _HostLink:
    """The loop side of a sink-host process: a ring of rows in shared memory, bounded in bytes,
    and frames written without blocking.

    Rows that do not fit in the ring (``queue_bytes``) are packed into a scratch block and not
    handed over (the host's sinks see the gap, count it and record it); control frames and
    events are always kept.
    """

    def __init__(self, factories: Sequence[SinkFactory], queue_samples: int, poll_s: float, queue_bytes: int) -> None:
        try:
            blob = pickle.dumps(list(factories))
        except Exception as exc:
            raise ConfigError(
                f"process=True needs picklable sink factories (e.g. functools.partial(McapSink, dir)): {exc}"
            ) from exc
        self._size = max(int(queue_bytes) // 8 * 8, 1 << 16)
        ring_path, self._mm = _ring_file(self._size)
        self._v = 0  # ring position of the next slot (virtual)
        self._claim_v = -1  # position of the claimed slot; -1: the claim is the scratch block
        self._scratch = bytearray(0)
        self._rb = 8
        self._seg_rows = 1
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        try:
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
            self._pending: deque[memoryview] = deque()
            self.error: str | None = None
            self.offer_item((blob, queue_samples, poll_s, ring_path, self._size))
            os.set_blocking(self._fd, False)
            self._drain(10.0)
            if self._recv(60.0) != "ready":
                self.proc.kill()
                raise LifecycleError(f"telemetry host process did not start: {self.error or 'no answer in 60 s'}")
        finally:
            os.unlink(ring_path)  # both sides have mapped it (or the start failed): nothing to leak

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

    # the store, called from the loop's thread
    def claim(self, rows: int) -> tuple[Any, int, int]:
        """A free slot of the ring for up to ``rows`` rows, or the scratch block if there is none."""
        nb = min(rows, self._seg_rows) * self._rb
        size = self._size
        v = self._v
        phys = v % size
        if phys + nb > size:  # a slot never wraps: start it at the beginning of the next lap
            v += size - phys
            phys = 0
        if self.error is None and v + nb - _U64.unpack_from(self._mm, 0)[0] <= size:
            self._claim_v = v
            return self._mm, _RING_HDR + phys, _RING_HDR + phys + nb
        self._claim_v = -1
        if len(self._scratch) < nb:
            self._scratch = bytearray(nb)
        return self._scratch, 0, nb

    def commit(self, first_index: int, buf: Any, start: int, n: int) -> None:
        v = self._claim_v
        if v < 0:
            return  # packed into the scratch block: lost, and the host sees the index gap
        self._v = v + n * self._rb
        self._push(_frame(_F_RING, _RING_REF.pack(first_index, n, v)))

    def commit_array(self, first_index: int, rows: np.ndarray, wait_s: float = 0.0) -> None:
        """Copy an open-loop block into ring slots, waiting up to ``wait_s`` for free ones."""
        data = np.ascontiguousarray(rows, dtype=np.float64)
        n, rb, i = int(data.shape[0]), self._rb, 0
        deadline = time.monotonic() + wait_s
        while i < n:
            buf, start, lim = self.claim(n - i)
            k = (lim - start) // rb
            v = self._claim_v
            if v < 0 and self.error is None and time.monotonic() < deadline and self.proc.poll() is None:
                self._pump()
                time.sleep(0.002)
                continue
            if v >= 0:
                buf[start : start + k * rb] = memoryview(data[i : i + k]).cast("B")
                self._v = v + k * rb
                left = max(0.0, deadline - time.monotonic())
                self._push(_frame(_F_BLOCK, _BLOCK_REF.pack(first_index + i, k, v, left)))
            i += k

    def offer_item(self, item: Any) -> None:
        self._push(_frame(_F_PICKLE, pickle.dumps(item)))

    def _push(self, frame: bytes) -> None:
        if self.error is not None:
            return
        self._pending.append(memoryview(frame))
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
                return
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
        self._rb = info.layout.width * 8
        self._seg_rows = max(1, self._size // (2 * self._rb))  # two slots at least fit in the ring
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
        try:
            self._mm.close()
        except BufferError:  # a view is still alive somewhere: the mapping goes with it
            pass


def _host_main() -> None:
    """The sink-host process (``python -m piezo_hil.telemetry._host``): frames on stdin, replies on stdout."""
    back = os.dup(1)
    os.dup2(2, 1)  # anything a sink prints goes to stderr, not into the reply channel
    fd = 0

    def reply(obj: Any) -> None:
        blob = pickle.dumps(obj)
        data = memoryview(struct.pack("<I", len(blob)) + blob)
        while data:
            data = data[os.write(back, data) :]

    factories: list[Any] = []
    queue_samples, poll_s = 1 << 20, 0.005
    ring: mmap.mmap | None = None
    size = 0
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
            wait_s = 0.0
            if kind in (_F_RING, _F_BLOCK) and workers is not None and ring is not None:
                if kind == _F_RING:
                    first, cnt, v = _RING_REF.unpack(payload)
                else:
                    first, cnt, v, wait_s = _BLOCK_REF.unpack(payload)
                arr = np.frombuffer(ring, np.float64, cnt * width, _RING_HDR + v % size).reshape(cnt, width).copy()
                _U64.pack_into(ring, 0, v + cnt * width * 8)  # the slot is free again
                arr.flags.writeable = False
                batch = _Batch(first, cnt, arr)
            elif kind == _F_PICKLE:
                obj = pickle.loads(payload)
                if ring is None:
                    blob, queue_samples, poll_s, ring_path, size = obj
                    factories = pickle.loads(blob)
                    rfd = os.open(ring_path, os.O_RDWR)
                    try:
                        ring = mmap.mmap(rfd, _RING_HDR + size)
                    finally:
                        os.close(rfd)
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
                w.offer(batch, wait_s)
        del buf[:off]
