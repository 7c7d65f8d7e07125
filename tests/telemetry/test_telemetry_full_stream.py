"""Every sample the bridge streams is recorded: open-loop phases are not decimated in the MCAP,
and open-loop blocks handed over faster than real time wait for the sinks instead of being lost."""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from piezo_hil.config import load_config
from piezo_hil.hal import open_bridge  # type: ignore[attr-defined]
from piezo_hil.jobs import default_recorder_factory, default_registry, run_job
from piezo_hil.telemetry.mcap_sink import McapSink
from piezo_hil.telemetry.publisher import Publisher
from piezo_hil.telemetry.replay import load_run


class _Counting:
    """The bridge, with every streamed chunk (inputs and measured outputs) kept aside."""

    def __init__(self, bridge: Any) -> None:
        self._b = bridge
        self.u: list[np.ndarray] = []
        self.y: list[np.ndarray] = []

    def stream(self, u_v: np.ndarray) -> Any:
        res = self._b.stream(u_v)
        self.u.append(np.asarray(u_v, dtype=float).copy())
        self.y.append(np.asarray(res.y_um, dtype=float).copy())
        return res

    def __getattr__(self, name: str) -> Any:
        return getattr(self._b, name)


@pytest.mark.parametrize("sinks_in", ["process", "thread"])
def test_open_loop_initialisation_records_every_streamed_sample(tmp_path: Path, sinks_in: str) -> None:
    # a short initialisation at 20 kHz: 2 x 12 V at 60 V/s plus the holds, some 10k samples
    cfg = load_config(overrides={"init.rate_v_per_s": 60.0, "init.hold_s": 0.05, "rates.stream_hz": 20_000.0,
                                 "recording.mcap_dir": str(tmp_path), "recording.sinks_in": sinks_in})
    bridge = _Counting(open_bridge("twin://"))
    try:
        out = run_job(default_registry(), "init", config=cfg, bridge=bridge,
                      recorder_factory=default_recorder_factory)
    finally:
        bridge.close()
    assert out.status == "ok", out.as_dict()
    (path,) = sorted(tmp_path.glob("*_init_*.mcap"))
    run = load_run(path, strict=True)
    streamed_u, streamed_y = np.concatenate(bridge.u), np.concatenate(bridge.y)
    assert streamed_u.size > 5_000
    # as many samples as the bridge streamed, in order, none lost, none added
    assert run.n == streamed_u.size and run.summary is not None and run.summary["lost"] == 0
    assert np.array_equal(run.index, np.arange(streamed_u.size))
    assert np.array_equal(run.u_v, streamed_u) and np.array_equal(run.y_um, streamed_y)
    assert np.all(np.diff(run.t_s) > 0)  # one continuous time axis at the stream rate
    assert np.allclose(np.diff(run.t_s), 1 / 20_000.0)


def test_job_recorder_stops_its_sink_host_when_the_run_closes(tmp_path: Path) -> None:
    cfg = load_config(overrides={"recording.mcap_dir": str(tmp_path)})   # sinks_in = "process" by default
    rec = default_recorder_factory("init", cfg, None)
    host = rec._publisher._host
    assert host is not None and host.proc.poll() is None
    for k in range(100):
        rec.sample(k * 1e-4, 0.01 * k, 0.02 * k, 0.0, 0.0, 0.0)
    summary = rec.close()
    assert host.proc.poll() is not None and rec._publisher._host is None
    assert summary.samples == 100 and summary.lost == 0
    run = load_run(summary.path, strict=True)
    assert run.n == 100 and np.allclose(run.y_um, 0.02 * np.arange(100))


class _SlowSink:
    """Takes 5 ms per block and holds at most 2000 samples in its queue."""

    name = "slow"
    path = None
    queue_samples = 2000

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.losses: list[tuple[int, int, str]] = []

    def open_run(self, info: Any) -> None: ...

    def write_block(self, block: Any) -> None:
        time.sleep(0.005)
        self.rows.append(np.array(block.rows[:, 1]))

    def write_event(self, event: Any) -> None: ...

    def write_loss(self, first_index: int, count: int, reason: str) -> None:
        self.losses.append((first_index, count, reason))

    def close_run(self, summary: Any) -> None: ...


def test_open_loop_blocks_wait_for_a_slow_sink_instead_of_dropping(tmp_path: Path) -> None:
    slow = _SlowSink()
    pub = Publisher([lambda: slow, functools.partial(McapSink, tmp_path)], batch_size=500)
    rec = pub.begin_run("import")
    n = 40_000  # 80 blocks of 500: far faster than the slow sink writes them
    t = np.arange(n) / 50_000.0
    u = np.arange(n, dtype=float)
    for a in range(0, n, 4000):
        rec.block(t[a : a + 4000], u[a : a + 4000], 2 * u[a : a + 4000])
    s = rec.close()
    assert s.lost == 0 and s.lost_by_sink == {"slow": 0, "mcap": 0} and not slow.losses
    assert np.array_equal(np.concatenate(slow.rows), u)
    run = load_run(s.path)
    assert run.n == n and np.array_equal(run.y_um, 2 * u)


def test_open_loop_blocks_wait_for_the_host_process_too(tmp_path: Path) -> None:
    # a ring of 64 KiB holds ~1000 rows of 7 values: 30k rows must wait for the host to free slots
    with Publisher([functools.partial(McapSink, tmp_path)], process=True, queue_bytes=64 << 10) as pub:
        rec = pub.begin_run("import")
        n = 30_000
        u = np.arange(n, dtype=float)
        rec.block(np.arange(n) / 50_000.0, u, -u)
        s = rec.close()
    assert s.lost == 0
    run = load_run(s.path)
    assert np.array_equal(run.index, np.arange(n)) and np.array_equal(run.y_um, -u)


class _Keeper:
    """Keeps every block it is given (the views themselves, not copies) until the run ends."""

    name = "keeper"
    path = None

    def __init__(self) -> None:
        self.blocks: list[Any] = []

    def open_run(self, info: Any) -> None: ...
    def write_block(self, block: Any) -> None: self.blocks.append(block)
    def write_event(self, event: Any) -> None: ...
    def write_loss(self, first_index: int, count: int, reason: str) -> None: ...
    def close_run(self, summary: Any) -> None: ...


def test_blocks_a_sink_keeps_are_never_overwritten() -> None:
    # 100k samples fill a dozen packing buffers: a buffer is reused only when no block of it is held
    keeper = _Keeper()
    rec = Publisher([lambda: keeper], batch_size=1000).begin_run("keep", term_names=("a",))
    n = 100_000
    for i in range(n):
        rec.sample(i * 2e-5, float(i), -float(i), None, 0.0, 0.0, (float(i % 7),), (), i % 3)
    assert rec.close().lost == 0
    rows = np.concatenate([b.rows for b in keeper.blocks])
    assert np.array_equal(np.concatenate([np.arange(b.first_index, b.first_index + b.n) for b in keeper.blocks]),
                          np.arange(n))
    i = np.arange(n, dtype=float)
    assert np.array_equal(rows[:, 1], i) and np.array_equal(rows[:, 2], -i) and np.isnan(rows[:, 3]).all()
    assert np.array_equal(rows[:, 7], i % 7) and np.array_equal(rows[:, 6], i % 3)
    assert all(not b.rows.flags.writeable for b in keeper.blocks)
