"""Publisher(process=True): the sinks run in a host process; nothing is lost, losses are counted."""

from __future__ import annotations

import functools
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from piezo_hil.errors import ConfigError
from piezo_hil.telemetry.mcap_sink import McapSink
from piezo_hil.telemetry.publisher import Publisher
from piezo_hil.telemetry.replay import load_run


def _run(pub: Publisher, n: int, pause_host: bool = False):
    rec = pub.begin_run("proc", term_names=("a",), theta_names=("b", "c"), sample_rate_hz=50_000)
    th = np.array([0.0, 0.0])
    host = pub._host.proc if pause_host else None  # type: ignore[union-attr]
    for i in range(n):
        th[0], th[1] = i * 0.25, -i
        rec.sample(i * 2e-5, 0.5 * i, 2.0 * i, None, 1.0 * i, 0.0, {"a": float(i % 11)}, th, i % 5)
        if i == 100 and host is not None:
            os.kill(host.pid, signal.SIGSTOP)  # the host stops reading: the pipe and the queue fill up
        if i == n // 2:
            rec.event("phase", "middle", i=i)
    if host is not None:
        os.kill(host.pid, signal.SIGCONT)
    return rec.close()


def test_process_mode_keeps_every_sample_over_several_runs(tmp_path: Path) -> None:
    with Publisher([functools.partial(McapSink, tmp_path)], process=True, batch_size=512) as pub:
        for _ in range(2):  # one host process serves run after run
            s = _run(pub, 30_000)
            assert (s.samples, s.lost, s.sink_errors) == (30_000, 0, {})
            run = load_run(s.path)
            i = np.arange(30_000)
            assert np.array_equal(run.index, i)
            assert np.array_equal(run.u_v, 0.5 * i) and np.array_equal(run.yd_um, 1.0 * i)
            assert np.array_equal(run.theta["b"], 0.25 * i) and np.array_equal(run.theta["c"], -1.0 * i)
            assert np.array_equal(run.terms["a"], i % 11) and np.array_equal(run.flags, i % 5)
            assert [e.fields["i"] for e in run.events] == [15_000]


def test_process_mode_counts_and_records_what_a_stalled_host_missed(tmp_path: Path) -> None:
    with Publisher([functools.partial(McapSink, tmp_path)], process=True, queue_bytes=1 << 20) as pub:
        s = _run(pub, 150_000, pause_host=True)  # 150k x 12 values = 14 MB > pipe + 1 MB queue
    assert s.lost > 0 and s.lost_by_sink == {"mcap": s.lost}
    run = load_run(s.path)
    assert run.finished and run.n + s.lost == 150_000
    lost_events = [e for e in run.events if e.kind == "telemetry.loss"]
    assert sum(e.fields["count"] for e in lost_events) == s.lost
    assert [(e.fields["first_index"], e.fields["count"]) for e in lost_events] == run.losses
    assert np.array_equal(run.u_v, 0.5 * run.index)  # what arrived is right


def test_a_dead_host_is_reported_and_the_loop_goes_on(tmp_path: Path) -> None:
    pub = Publisher([functools.partial(McapSink, tmp_path)], process=True)
    rec = pub.begin_run("dies", theta_names=("b",))
    for i in range(2000):
        rec.sample(i * 2e-5, 0.0, 0.0, None, 0.0, 0.0, (), (0.0,), 0)
    pub._host.proc.kill()  # type: ignore[union-attr]
    pub._host.proc.wait()  # type: ignore[union-attr]
    for i in range(2000, 200_000):  # must not raise or block
        rec.sample(i * 2e-5, 0.0, 0.0, None, 0.0, 0.0, (), (0.0,), 0)
    s = rec.close(timeout_s=5.0)
    assert "host" in s.sink_errors and s.lost == 200_000
    pub.close()


def test_process_mode_refuses_unpicklable_sinks(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="picklable"):
        Publisher([lambda: McapSink(tmp_path)], process=True)


_LOOP = """
import functools, sys, time
from piezo_hil.telemetry.mcap_sink import McapSink
from piezo_hil.telemetry.publisher import Publisher
pub = Publisher([functools.partial(McapSink, path=sys.argv[1])], process=True)
rec = pub.begin_run("orphan", theta_names=("b",))
i = 0
while True:
    rec.sample(i * 2e-5, float(i), 0.0, None, 0.0, 0.0, (), (1.0,), 0)
    if i == 40_000:
        print("running", flush=True)
    if i % 1000 == 999:
        time.sleep(0.002)
    i += 1
"""


def test_host_finishes_the_file_when_the_loop_process_is_killed(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    script = tmp_path / "loop.py"
    script.write_text(_LOOP)
    out = tmp_path / "orphan.mcap"
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(root)})
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "running"
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # the host sees the pipe close and finishes
        run = load_run(out)
        if run.finished:
            break
        time.sleep(0.2)
    assert run.finished, run.problem
    # what reached the host before the kill (the last batches may still have been in the loop's process)
    assert run.n > 20_000 and np.array_equal(run.index, np.arange(run.n))
    assert np.array_equal(run.u_v, np.arange(run.n, dtype=float))
    assert run.summary["samples"] == run.n


def test_process_mode_keeps_samples_and_blocks_in_order(tmp_path: Path) -> None:
    with Publisher([functools.partial(McapSink, tmp_path)], process=True, batch_size=300) as pub:
        rec = pub.begin_run("mixed", theta_names=("b",))
        for i in range(1000):
            rec.sample(i * 1e-4, float(i), 0.0, None, 0.0, 0.0, (), (0.0,), 0)
        t = (1000 + np.arange(2500)) * 1e-4
        rec.block(t, np.arange(1000, 3500, dtype=float), np.zeros(2500), theta={"b": np.ones(2500)})
        for i in range(3500, 4000):
            rec.sample(i * 1e-4, float(i), 0.0, None, 0.0, 0.0, (), (0.0,), 0)
        s = rec.close()
    run = load_run(s.path)
    assert np.array_equal(run.index, np.arange(4000)) and np.array_equal(run.u_v, np.arange(4000.0))
    assert (run.theta["b"][1000:3500] == 1).all() and (run.theta["b"][3500:] == 0).all()
