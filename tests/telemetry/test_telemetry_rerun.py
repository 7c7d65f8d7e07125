"""The Rerun sink, checked with Rerun's own tools: rrd verify, RrdReader, a headless gRPC server."""

from __future__ import annotations

import functools
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("CI", "1")  # no analytics from the SDK or the CLI

from rerun.chunk import RrdReader  # noqa: E402

from piezo_hil.errors import ConfigError  # noqa: E402
from piezo_hil.telemetry.publisher import Publisher  # noqa: E402
from piezo_hil.telemetry.rerun_sink import RerunSink  # noqa: E402

RERUN = str(Path(sys.executable).with_name("rerun"))
ENV = {**os.environ, "CI": "1"}


def _produce(n: int, seed: int = 7) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "t": np.arange(n) / 50_000.0,
        "u": rng.uniform(-2, 10, n),
        "y": rng.normal(5, 3, n),
        "yd": rng.normal(5, 3, n),
        "th": rng.normal(0, 1, n),
    }


def _record(sink_factory, d: dict[str, np.ndarray]):
    pub = Publisher([sink_factory], batch_size=700)
    rec = pub.begin_run("track", config={"k": 1}, term_names=("u_s",), theta_names=("theta_1",), sample_rate_hz=50_000)
    for i in range(len(d["t"])):
        rec.sample(float(d["t"][i]), float(d["u"][i]), float(d["y"][i]), None, float(d["yd"][i]), 0.0,
                   {"u_s": 0.5}, (float(d["th"][i]),), 0)
        if i == 1000:
            rec.event("fault", "watchdog expired", code=3)
    return rec.close()


def _read(path: Path) -> dict[str, tuple[np.ndarray, list]]:
    """entity -> (time in s, values) of every non-static row, in time order."""
    acc: dict[str, tuple[list, list]] = {}
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        if "time" not in rb.schema.names:
            continue
        ent = str(chunk.entity_path)
        val_col = [c for c in rb.schema.names if c.endswith(("Scalars:scalars", "Points2D:positions", "TextLog:text"))]
        if not val_col:
            continue
        ts = rb.column("time").cast("int64").to_numpy() / 1e9
        vals = rb.column(val_col[0]).to_pylist()
        a = acc.setdefault(ent, ([], []))
        a[0].extend(ts.tolist())
        a[1].extend(v[0] if len(v) == 1 else v for v in vals)
    out = {}
    for ent, (ts, vals) in acc.items():
        order = np.argsort(ts, kind="stable")
        out[ent] = (np.asarray(ts)[order], [vals[k] for k in order])
    return out


def test_saved_rrd_verifies_and_reads_back_what_was_sent(tmp_path: Path) -> None:
    d = _produce(30_000)
    rrd = tmp_path / "run.rrd"
    s = _record(functools.partial(RerunSink, save=rrd, max_rate_hz=10_000, loop_rate_hz=1_000), d)
    assert s.lost == 0 and s.sink_errors == {}
    res = subprocess.run([RERUN, "rrd", "verify", str(rrd)], env=ENV, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    got = _read(rrd)
    # viewer decimation 50 kHz -> 10 kHz: every 5th sample, values exact
    t, u = got["/control/u_v"]
    assert np.allclose(t, d["t"][::5], atol=1e-9) and np.array_equal(np.asarray(u), d["u"][::5])
    assert np.array_equal(np.asarray(got["/position/y_um"][1]), d["y"][::5])
    assert np.array_equal(np.asarray(got["/position/yd_um"][1]), d["yd"][::5])
    assert np.array_equal(np.asarray(got["/error/e_um"][1]), (d["y"] - d["yd"])[::5])
    assert np.array_equal(np.asarray(got["/theta/theta_theta_1"][1]), d["th"][::5])
    assert "/position/y_true_um" not in got  # no truth on this run: nothing drawn
    # hysteresis loop at 1 kHz: points (u, -y)
    pts = np.asarray(got["/loop"][1])
    assert np.allclose(pts, np.column_stack([d["u"][::50], -d["y"][::50]]).astype(np.float32))
    texts = got["/events"][1]
    assert texts[0].startswith("[fault] watchdog expired") and '"code": 3' in texts[0]
    assert texts[-1].startswith("[run.end] 30000 samples")


def test_full_rate_to_the_viewer_when_asked(tmp_path: Path) -> None:
    d = _produce(12_000, seed=8)
    rrd = tmp_path / "full.rrd"
    _record(functools.partial(RerunSink, save=rrd, max_rate_hz=50_000), d)
    t, u = _read(rrd)["/control/u_v"]
    assert len(u) == 12_000 and np.array_equal(np.asarray(u), d["u"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the CLI's --save writes none (known)
def test_live_run_reaches_a_headless_rerun_server(tmp_path: Path) -> None:
    port = _free_port()
    out = tmp_path / "received.rrd"
    server = subprocess.Popen(
        [RERUN, "--bind", "127.0.0.1", "--port", str(port), "--save", str(out)],
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        while True:
            assert server.poll() is None, "rerun server exited"
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "rerun server did not listen"
                time.sleep(0.1)
        d = _produce(20_000, seed=9)
        s = _record(functools.partial(RerunSink, connect_url=f"rerun+http://127.0.0.1:{port}/proxy"), d)
        assert s.lost == 0 and s.sink_errors == {}
        time.sleep(1.0)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    got = _read(out)
    t, u = got["/control/u_v"]
    assert np.array_equal(np.asarray(u), d["u"][::10])  # the default 5 kHz for the viewer
    assert got["/events"][1][-1].startswith("[run.end] 20000 samples")


def test_an_unreachable_viewer_is_a_sink_error_not_a_silent_loss() -> None:
    port = _free_port()  # nothing listens there
    pub = Publisher([functools.partial(RerunSink, connect_url=f"rerun+http://127.0.0.1:{port}/proxy")])
    rec = pub.begin_run("x")
    for i in range(3000):
        rec.sample(i * 1e-3, 0.0, 0.0, None, 0.0, 0.0)
    s = rec.close()
    assert "no Rerun viewer or server at" in s.sink_errors["rerun"]
    assert s.lost == 3000


def test_rerun_sink_needs_a_destination() -> None:
    with pytest.raises(ConfigError, match="needs a destination"):
        RerunSink()
    with pytest.raises(ConfigError, match="either spawn"):
        RerunSink(spawn=True, connect_url="rerun+http://127.0.0.1:1/proxy")
