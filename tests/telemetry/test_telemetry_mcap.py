"""The MCAP sink stores every sample exactly, with its schemas, metadata and attachments."""

from __future__ import annotations

import functools
import json
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import piezo_hil
from piezo_hil.errors import ConfigError, DataError, LifecycleError
from piezo_hil.telemetry.mcap_sink import McapSink
from piezo_hil.telemetry.publisher import NullRecorder, Publisher
from piezo_hil.telemetry.replay import load_run
from piezo_hil.telemetry.schema import SampleLayout

TERMS = ("u_a", "u_s1", "u_s2")
THETA = ("theta_1", "theta_2", "θ̂ 3")  # a non-identifier name must survive the ros2msg field naming


def _produce(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = {
        "t_s": np.arange(n) / 50_000.0,
        "u_v": rng.uniform(-2, 10, n),
        "y_um": rng.normal(5, 3, n),
        "y_true_um": rng.normal(5, 3, n),
        "yd_um": rng.normal(5, 3, n),
        "yd_dot_um_s": rng.normal(0, 1e3, n),
        "flags": rng.integers(0, 2**31, n).astype(np.uint32),
        "terms": rng.normal(0, 1, (n, len(TERMS))),
        "theta": rng.normal(0, 1, (n, len(THETA))),
    }
    d["y_true_um"][rng.random(n) < 0.1] = np.nan  # the bench has no truth: NaN must round-trip
    return d


def _record(pub: Publisher, d: dict[str, np.ndarray], events_every: int = 0, **kw: object):
    rec = pub.begin_run(
        "track",
        config={"controller": {"k": 3.0, "gains": [1, 2]}, "rate_hz": 50_000},
        model={"k": 0.87, "h": np.array([1.0, 2.0])},
        bridge_info={"identity": "twin p753_e501", "version": "1.2", "serial": 42},
        term_names=TERMS,
        theta_names=THETA,
        **kw,
    )
    n = len(d["t_s"])
    for i in range(n):
        terms = dict(zip(TERMS, d["terms"][i].tolist()))
        y_true = d["y_true_um"][i]
        rec.sample(
            float(d["t_s"][i]),
            float(d["u_v"][i]),
            float(d["y_um"][i]),
            None if np.isnan(y_true) else float(y_true),
            float(d["yd_um"][i]),
            float(d["yd_dot_um_s"][i]),
            terms,
            d["theta"][i],  # a numpy row, as a controller may hold it
            int(d["flags"][i]),
        )
        if events_every and i % events_every == 0:
            rec.event("phase", f"sample {i}", index=i, ok=True)
    return rec.close()


def _assert_same(run, d: dict[str, np.ndarray]) -> None:
    n = len(d["t_s"])
    assert run.n == n
    assert np.array_equal(run.index, np.arange(n)), "samples lost, duplicated or reordered"
    for f in ("t_s", "u_v", "y_um", "yd_um", "yd_dot_um_s"):
        assert np.array_equal(run.columns[f], d[f]), f
    assert np.array_equal(run.y_true_um, d["y_true_um"], equal_nan=True)
    assert np.array_equal(run.flags, d["flags"])
    assert np.array_equal(run.e_um, d["y_um"] - d["yd_um"])
    for k, name in enumerate(TERMS):
        assert np.array_equal(run.terms[name], d["terms"][:, k]), name
    for k, name in enumerate(THETA):
        assert np.array_equal(run.theta[name], d["theta"][:, k]), name


def test_every_sample_reads_back_exactly(tmp_path: Path) -> None:
    d = _produce(60_000, seed=1)
    pub = Publisher([functools.partial(McapSink, tmp_path)], batch_size=333)  # odd: partial blocks
    s = _record(pub, d, events_every=10_000, sample_rate_hz=50_000)
    assert (s.samples, s.lost, s.events, s.sink_errors) == (60_000, 0, 6, {})
    run = load_run(s.path)
    assert run.finished and run.problem is None
    _assert_same(run, d)
    assert [e.fields["index"] for e in run.events] == list(range(0, 60_000, 10_000))
    assert run.events[1].t_s == d["t_s"][10_000] and run.events[1].kind == "phase"
    assert run.config == {"controller": {"k": 3.0, "gains": [1, 2]}, "rate_hz": 50_000}
    assert run.model == {"k": 0.87, "h": [1.0, 2.0]}
    assert run.bridge_info["identity"] == "twin p753_e501"
    assert run.metadata["piezo_hil.bridge"]["serial"] == "42"
    assert run.run["software_version"] == piezo_hil.__version__
    assert run.summary == {**run.summary, "samples": 60_000, "lost": 0, "lost_by_sink": {"mcap": 0}}
    assert run.losses == []
    # 100 Hz decimated JSON channel for Foxglove: every 500th sample
    assert run.decimated_count == 60_000 // 500


@pytest.mark.parametrize("compression", ["lz4", "zstd"])
def test_file_layout_is_chunked_compressed_indexed_with_schemas(tmp_path: Path, compression: str) -> None:
    d = _produce(20_000, seed=2)
    sink = functools.partial(McapSink, tmp_path, chunk_size=64 * 1024, compression=compression)
    s = _record(Publisher([sink]), d, events_every=5000)
    with open(s.path, "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        assert summ is not None and summ.statistics is not None
        assert len(summ.chunk_indexes) > 3
        assert {c.compression for c in summ.chunk_indexes} == {compression}
        # Foxglove's indexed reader needs the message indexes of every chunk
        assert all(c.message_index_offsets for c in summ.chunk_indexes)
        enc = {ch.topic: (summ.schemas[ch.schema_id].encoding, ch.message_encoding) for ch in summ.channels.values()}
        assert enc == {
            "/samples": ("ros2msg", "cdr"),
            "/samples/decimated": ("jsonschema", "json"),
            "/events": ("jsonschema", "json"),
        }
        names = {a.name for a in reader.iter_attachments()}
        assert names == {"config.json", "model.json", "bridge.json"}
        dec = []
        for schema, channel, msg in reader.iter_messages(topics=["/samples/decimated", "/events"]):
            body = json.loads(msg.data, parse_constant=_no_nan)  # strict JSON: NaN must be null
            if channel.topic == "/samples/decimated":
                dec.append(body)
            assert set(body["timestamp"]) == {"sec", "nsec"}
            assert body["timestamp"]["sec"] * 10**9 + body["timestamp"]["nsec"] == msg.log_time
            assert json.loads(schema.data)["type"] == "object"
        # the decimated samples carry the exact values (every 500th, from index 0), e and nulls for NaN
        assert [b["index"] for b in dec] == list(range(0, 20_000, 500))
        for b in dec:
            i = b["index"]
            assert b["u_v"] == d["u_v"][i] and b["flags"] == d["flags"][i]
            assert b["e_um"] == d["y_um"][i] - d["yd_um"][i]
            assert b["theta"]["θ̂ 3"] == d["theta"][i, 2] and b["terms"]["u_s2"] == d["terms"][i, 2]
            assert b["y_true_um"] == (None if np.isnan(d["y_true_um"][i]) else d["y_true_um"][i])
        for schema, _, _ in reader.iter_messages(topics=["/samples"]):
            text = schema.data.decode()
            assert "float64[] theta_3" in text and "uint32[] flags" in text and "uint64 first_index" in text
    _assert_same(load_run(s.path), d)


def _no_nan(token: str) -> float:
    raise AssertionError(f"{token} in a JSON message: not valid JSON for Foxglove")


def test_cdr_block_layout_matches_hand_encoding() -> None:
    """Two samples, no terms: the bytes a ROS 2 CDR (little endian) encoder would produce."""
    lay = SampleLayout((), ("a",))
    rows = np.array([[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 7, 9.0], [0.5, 1.5, 2.5, 3.5, 4.5, 5.5, 8, 9.5]])
    data = lay.encode_block(12, rows)
    expect = b"\x00\x01\x00\x00" + struct.pack("<Q", 12)
    for col in (0, 1, 2, 3, 4, 5, 7):  # float64[]: uint32 length, pad to 8, doubles
        expect += struct.pack("<II2d", 2, 0, rows[0, col], rows[1, col])
    expect += struct.pack("<3I", 2, 7, 8)
    assert data == expect
    first, cols = lay.decode_block(data)
    assert first == 12 and cols["theta_a"].tolist() == [9.0, 9.5] and cols["flags"].tolist() == [7, 8]
    with pytest.raises(DataError, match="does not match the layout"):
        lay.decode_block(data[:-4])


def test_open_loop_blocks_read_back(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    pub = Publisher([functools.partial(McapSink, tmp_path)], batch_size=1000)
    rec = pub.begin_run("identify", theta_names=("k",))
    t = np.arange(2500) / 1e4
    u = rng.uniform(-2, 10, 2500)
    y = rng.normal(size=2500)
    rec.block(t[:1200], u[:1200], y[:1200])
    rec.event("phase", "second block")
    rec.block(t[1200:], u[1200:], y[1200:], y_true_um=y[1200:] + 1, theta={"k": np.ones(1300)})
    s = rec.close()
    run = load_run(s.path)
    assert np.array_equal(run.index, np.arange(2500))
    assert np.array_equal(run.u_v, u) and np.array_equal(run.y_um, y)
    assert np.isnan(run.y_true_um[:1200]).all() and np.array_equal(run.y_true_um[1200:], y[1200:] + 1)
    assert np.isnan(run.theta["k"][:1200]).all() and (run.theta["k"][1200:] == 1).all()
    assert run.events[0].t_s == t[1199]
    with pytest.raises(DataError, match="u_v has shape"):
        rec2 = pub.begin_run("bad")
        rec2.block(t, u[:10], y)
    rec2.close()


def test_bad_input_names_what_is_wrong(tmp_path: Path) -> None:
    pub = Publisher([functools.partial(McapSink, tmp_path)])
    rec = pub.begin_run("x", term_names=("a", "b"), theta_names=("t",))
    with pytest.raises(DataError, match="do not match term_names"):
        rec.sample(0.0, 0, 0, 0, 0, 0, {"b": 1.0, "a": 2.0}, (1.0,))
    with pytest.raises(DataError, match="1 theta values given, theta_names has 1|0 theta values"):
        rec.sample(0.0, 0, 0, 0, 0, 0, {"a": 1.0, "b": 2.0}, ())
    rec.sample(0.0, 0, 0, 0, 0, 0, {"a": 1.0, "b": 2.0}, (1.0,))
    s = rec.close()
    assert s.samples == 1 and load_run(s.path).n == 1
    with pytest.raises(LifecycleError, match="closed"):
        rec.event("late", "after close")
    with pytest.raises(LifecycleError, match="closed"):
        rec.sample(1.0, 0, 0, 0, 0, 0, {"a": 1.0, "b": 2.0}, (1.0,))
    with pytest.raises(LifecycleError, match="already closed"):
        rec.close()
    with pytest.raises(ConfigError, match="compression 'gzip'"):
        McapSink(tmp_path, compression="gzip")
    with pytest.raises(DataError, match="duplicate theta names"):
        pub.begin_run("y", theta_names=("a", "a"))
    # terms changing length mid-run is caught at the next batch boundary, with the reason
    rec = Publisher([], batch_size=4).begin_run("z", term_names=("a",))
    with pytest.raises(DataError, match="changed length mid-run"):
        for i in range(8):
            rec.sample(i, 0, 0, 0, 0, 0, (1.0,) if i < 2 else (1.0, 2.0))


def test_failing_sink_is_reported_and_does_not_stop_the_others(tmp_path: Path) -> None:
    class Broken:
        name = "broken"
        path = None

        def open_run(self, info): pass
        def write_block(self, block): raise OSError("disk full")
        def write_event(self, event): pass
        def write_loss(self, first_index, count, reason): pass
        def close_run(self, summary): pass

    d = _produce(5000, seed=4)
    s = _record(Publisher([Broken, functools.partial(McapSink, tmp_path)], batch_size=500), d)
    assert s.sink_errors == {"broken": "OSError: disk full"}
    assert s.lost_by_sink == {"broken": 5000, "mcap": 0}
    run = load_run(s.path)
    _assert_same(run, d)
    assert run.summary["sink_errors"] == {"broken": "OSError: disk full"}


def test_null_recorder_has_the_same_methods() -> None:
    rec = NullRecorder()
    rec.sample(0.0, 0.0, 0.0, None, 0.0, 0.0, {}, (), 0)
    rec.block(np.zeros(3), np.zeros(3), np.zeros(3))
    rec.event("phase", "x", a=1)
    assert rec.close().samples == 0


RERUN = str(Path(__import__("sys").executable).with_name("rerun"))


def test_rerun_independent_mcap_reader_decodes_every_sample(tmp_path: Path) -> None:
    """Rerun's own (Rust) MCAP + ROS 2 CDR decoder reads the file and agrees on every value."""
    import os
    import subprocess

    from rerun.chunk import RrdReader

    env = {**os.environ, "CI": "1"}
    d = _produce(9_000, seed=5)
    s = _record(Publisher([functools.partial(McapSink, tmp_path)], batch_size=1000), d)
    chk = subprocess.run([RERUN, "mcap", "check", s.path], env=env, capture_output=True, text=True, timeout=60)
    assert chk.returncode == 0, chk.stdout + chk.stderr
    rrd = tmp_path / "conv.rrd"
    conv = subprocess.run([RERUN, "mcap", "convert", s.path, "-o", str(rrd)], env=env, capture_output=True,
                          text=True, timeout=60)
    assert conv.returncode == 0, conv.stdout + conv.stderr
    blocks = []
    for chunk in RrdReader(rrd).stream():
        rb = chunk.to_record_batch()
        col = "piezo_hil_msgs.msg.SampleBlock:message"
        if str(chunk.entity_path) == "/samples" and col in rb.schema.names:
            blocks += [m[0] for m in rb.column(col).to_pylist()]
    blocks.sort(key=lambda b: b["first_index"])
    cat = {k: np.concatenate([np.asarray(b[k]) for b in blocks]) for k in blocks[0] if k != "first_index"}
    assert [b["first_index"] for b in blocks] == sorted({b["first_index"] for b in blocks})
    assert np.array_equal(cat["u_v"], d["u_v"]) and np.array_equal(cat["yd_dot_um_s"], d["yd_dot_um_s"])
    assert np.array_equal(cat["y_true_um"], d["y_true_um"], equal_nan=True)
    assert np.array_equal(cat["flags"], d["flags"])
    assert np.array_equal(cat["theta_3"], d["theta"][:, 2]) and np.array_equal(cat["term_u_s1"], d["terms"][:, 1])


def test_sample_captured_before_the_first_call(tmp_path: Path) -> None:
    """Procedures keep ``sample = rec.sample`` before their loop: that must record, then refuse."""
    rec = Publisher([functools.partial(McapSink, tmp_path)]).begin_run("cap", theta_names=("a",))
    sample = rec.sample
    for i in range(5000):
        sample(i * 1e-4, float(i), 0.0, None, 0.0, 0.0, (), np.array([2.0 * i]), 0)
    assert rec.sample is sample
    s = rec.close()
    run = load_run(s.path)
    assert np.array_equal(run.u_v, np.arange(5000.0)) and np.array_equal(run.theta["a"], 2.0 * np.arange(5000))
    with pytest.raises(LifecycleError, match="closed"):
        sample(1.0, 0.0, 0.0, None, 0.0, 0.0, (), np.array([0.0]), 0)


def test_terms_as_any_mapping_or_sequence(tmp_path: Path) -> None:
    from collections import OrderedDict
    from types import MappingProxyType

    pub = Publisher([functools.partial(McapSink, tmp_path)])
    for terms in (OrderedDict(a=1.5, b=-2.0), MappingProxyType({"a": 1.5, "b": -2.0}), (1.5, -2.0), [1.5, -2.0]):
        rec = pub.begin_run("m", term_names=("a", "b"))
        for i in range(3):
            rec.sample(i * 1e-3, 0.0, 0.0, 0.0, 0.0, 0.0, terms)
        run = load_run(rec.close().path)
        assert run.terms["a"].tolist() == [1.5] * 3 and run.terms["b"].tolist() == [-2.0] * 3, type(terms)
