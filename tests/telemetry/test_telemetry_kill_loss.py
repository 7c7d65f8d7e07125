"""A killed writer leaves a readable prefix; a sink that falls behind loses samples loudly."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from piezo_hil.telemetry.mcap_sink import McapSink
from piezo_hil.telemetry.publisher import Publisher
from piezo_hil.telemetry.replay import load_run

ROOT = Path(__file__).resolve().parents[2]

_WRITER = textwrap.dedent(
    """
    import functools, sys, time
    from piezo_hil.telemetry.mcap_sink import McapSink
    from piezo_hil.telemetry.publisher import Publisher
    path = sys.argv[1]
    pub = Publisher([functools.partial(McapSink, path=path, chunk_size=32 * 1024, flush_s=0.05)], batch_size=500)
    rec = pub.begin_run("killed", config={"k": 1}, term_names=("a",), theta_names=("th",))
    i = 0
    while True:  # forever, paced: the parent kills it mid-run
        rec.sample(i * 2e-5, 0.5 * i, 2.0 * i, None, 1.0 * i, 0.0, {"a": -1.0 * i}, (i % 13,), i % 3)
        if i % 2000 == 1999:
            rec.event("tick", "progress", i=i)
            time.sleep(0.005)
        i += 1
    """
)


def test_killed_writer_leaves_every_complete_chunk_readable(tmp_path: Path) -> None:
    script = tmp_path / "writer.py"
    script.write_text(_WRITER)
    out = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(script), str(out)], env=env)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 400_000):
            assert proc.poll() is None, "writer died on its own"
            time.sleep(0.05)
        assert out.stat().st_size >= 400_000, "writer did not get going"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL

    # the plain indexed reading fails on a file without footer...
    with open(out, "rb") as f:
        try:
            list(make_reader(f).iter_messages())
            indexed_ok = True
        except Exception:
            indexed_ok = False
    assert not indexed_ok
    # Rerun's independent reader agrees: refused as is, readable with recovery
    env = {**os.environ, "CI": "1"}
    rerun = str(Path(sys.executable).with_name("rerun"))
    plain = subprocess.run([rerun, "mcap", "check", str(out)], env=env, capture_output=True, text=True, timeout=60)
    assert plain.returncode != 0
    rec = subprocess.run([rerun, "mcap", "check", "--recover", str(out)], env=env, capture_output=True, text=True,
                         timeout=60)
    assert rec.returncode == 0 and "/samples" in rec.stdout, rec.stdout + rec.stderr
    # ...our reader recovers every complete chunk and says the file was not finished
    run = load_run(out)
    assert not run.finished
    assert "not finished" in run.problem
    assert run.summary is None
    n = run.n
    assert n > 10_000
    i = np.arange(n)
    assert np.array_equal(run.index, i), "recovered prefix has gaps, duplicates or reordering"
    assert np.array_equal(run.u_v, 0.5 * i) and np.array_equal(run.y_um, 2.0 * i)
    assert np.array_equal(run.terms["a"], -1.0 * i) and np.array_equal(run.theta["th"], i % 13)
    assert np.array_equal(run.flags, i % 3) and np.isnan(run.y_true_um).all()
    assert run.config == {"k": 1}  # attachments are written before the samples
    assert run.events and all(e.fields["i"] < n + 2000 for e in run.events)


class _SlowSink:
    """Takes 20 ms per block: at 50 kHz with 200-sample batches it falls far behind."""

    name = "slow"
    path = None
    queue_samples = 1000  # its own bound; the MCAP sink keeps the publisher's default

    def __init__(self) -> None:
        self.blocks: list[tuple[int, int]] = []
        self.losses: list[tuple[int, int, str]] = []

    def open_run(self, info): pass

    def write_block(self, block):
        time.sleep(0.02)
        self.blocks.append((block.first_index, block.n))

    def write_event(self, event): pass

    def write_loss(self, first_index, count, reason):
        self.losses.append((first_index, count, reason))

    def close_run(self, summary): pass


def _run_fast(pub: Publisher, n: int) -> object:
    rec = pub.begin_run("loss", theta_names=("th",))
    for i in range(n):
        rec.sample(i * 2e-5, float(i), 0.0, 0.0, 0.0, 0.0, (), (1.0,), 0)
    return rec.close()


def test_slow_sink_loses_samples_counted_while_mcap_keeps_all(tmp_path: Path) -> None:
    slow = _SlowSink()
    pub = Publisher([lambda: slow, functools.partial(McapSink, tmp_path)], batch_size=200)
    s = _run_fast(pub, 40_000)
    assert s.lost_by_sink["mcap"] == 0
    lost = s.lost_by_sink["slow"]
    assert lost > 0 and s.lost == lost
    assert sum(n for _, n in slow.blocks) + lost == 40_000  # every sample either written or counted
    assert sum(c for _, c, _ in slow.losses) == lost  # and the sink was told of every gap
    assert all(r == "queue full" for _, _, r in slow.losses)
    run = load_run(s.path)
    assert np.array_equal(run.index, np.arange(40_000))
    assert run.summary["lost_by_sink"] == {"slow": lost, "mcap": 0}


def test_slow_mcap_sink_writes_its_loss_into_the_recording(tmp_path: Path) -> None:
    class SlowMcap(McapSink):
        def write_block(self, block):
            time.sleep(0.02)
            super().write_block(block)

    pub = Publisher([functools.partial(SlowMcap, tmp_path)], batch_size=200, queue_samples=1000)
    s = _run_fast(pub, 30_000)
    assert s.lost > 0
    run = load_run(s.path)
    assert run.finished
    loss_events = [e for e in run.events if e.kind == "telemetry.loss"]
    assert sum(e.fields["count"] for e in loss_events) == s.lost == run.summary["lost"]
    # the gaps seen in the sample indices are exactly the reported losses
    assert [(e.fields["first_index"], e.fields["count"]) for e in loss_events] == run.losses
    assert run.n + s.lost == 30_000
    assert np.array_equal(run.u_v, run.index.astype(float))  # what is there is right
