"""A recorded MCAP run replays into Rerun with the live blueprint, and renders into a report."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("CI", "1")

from rerun.chunk import RrdReader  # noqa: E402

from piezo_hil.errors import DataError  # noqa: E402
from piezo_hil.telemetry.mcap_sink import McapSink  # noqa: E402
from piezo_hil.telemetry.publisher import Publisher  # noqa: E402
from piezo_hil.telemetry.replay import load_run, replay_to_rerun  # noqa: E402
from piezo_hil.telemetry.report import _run_metrics, find_period_s, render_report  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FS, F, T = 50_000.0, 100.0, 0.2  # 100 Hz reference, 20 periods


def _tracking_run(tmp_path: Path) -> tuple[str, dict[str, np.ndarray]]:
    """y_d = 1.2 (1 − cos 2π f t) µm; e = 100 nm for t < 50 ms then 10 nm (an analytic oracle)."""
    n = int(T * FS)
    t = np.arange(n) / FS
    yd = 1.2 * (1 - np.cos(2 * np.pi * F * t))
    e = np.where(t < 0.05, 0.1, 0.01)
    y = yd + e
    u = 0.8 * y + 0.3 * np.sin(2 * np.pi * F * t)
    pub = Publisher([functools.partial(McapSink, tmp_path)])
    rec = pub.begin_run(
        "track", config={"trajectory": {"kind": "sine", "frequency_hz": F}}, model={"k": 1.25, "h1": 0.1},
        bridge_info={"identity": "twin"}, theta_names=("theta_1", "theta_2"), sample_rate_hz=FS,
    )
    for i in range(n):
        rec.sample(t[i], u[i], y[i], y[i], yd[i], 0.0, (), (1.0 + t[i], -t[i]), 0)
        if i == n // 2:
            rec.event("phase", "halfway")
    s = rec.close()
    return s.path, {"t": t, "u": u, "y": y, "yd": yd, "e": e}


def test_metrics_match_the_analytic_values(tmp_path: Path) -> None:
    path, d = _tracking_run(tmp_path)
    run = load_run(path)
    period = find_period_s(run.config)
    assert period == pytest.approx(0.01)
    m, used = _run_metrics(run.t_s, run.y_um, run.yd_um, period)
    assert m is not None and used == period
    tf = d["t"][-1]
    l2 = np.sqrt((0.1**2 * 0.05 + 0.01**2 * (tf - 0.05)) / tf) * 1e3
    assert m.L2_nm == pytest.approx(l2, rel=2e-3)
    assert m.e_M_nm == pytest.approx(100.0)
    assert m.e_F_nm == pytest.approx(10.0)  # the 100 nm start is outside the last two periods
    # without a reference there are no metrics; a period longer than half the run falls back
    assert _run_metrics(run.t_s, run.y_um, np.full(run.n, np.nan), period) == (None, None)
    m_long, used_long = _run_metrics(run.t_s, run.y_um, run.yd_um, 10.0 * tf)
    assert used_long is None and m_long is not None and m_long.e_F_nm == pytest.approx(10.0)


def test_report_renders_figures_and_summary_from_the_cli(tmp_path: Path) -> None:
    path, _ = _tracking_run(tmp_path)
    out = tmp_path / "report"
    res = subprocess.run(
        [sys.executable, "-m", "piezo_hil.telemetry.report", path, "--out", str(out)],
        env={**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}, capture_output=True, text=True, timeout=120,
    )
    assert res.returncode == 0, res.stderr
    for name in ("trajectory", "error", "input", "theta", "loop"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    md = (out / "summary.md").read_text()
    assert "| 100 | 10 |" in md  # e_M and e_F in nm
    assert '"k": 1.25' in md and "halfway" in md and "lost samples: 0" in md


def test_report_refuses_an_empty_run(tmp_path: Path) -> None:
    s = Publisher([functools.partial(McapSink, tmp_path)]).begin_run("empty").close()
    with pytest.raises(DataError, match="no samples"):
        render_report(s.path, tmp_path / "r")


def _scalars(rrd: Path, entity: str) -> np.ndarray:
    vals: list[tuple[int, float]] = []
    for chunk in RrdReader(rrd).stream():
        rb = chunk.to_record_batch()
        if str(chunk.entity_path) == entity and "time" in rb.schema.names:
            ts = rb.column("time").cast("int64").to_pylist()
            vs = [v[0] for v in rb.column("Scalars:scalars").to_pylist()]
            vals += list(zip(ts, vs))
    vals.sort()
    return np.array([v for _, v in vals])


def test_replay_opens_the_run_in_rerun_with_the_blueprint(tmp_path: Path) -> None:
    path, d = _tracking_run(tmp_path)
    rrd = tmp_path / "replay.rrd"
    s = replay_to_rerun(path, save=rrd)
    assert s.samples == len(d["t"])
    res = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(rrd)],
                         env={**os.environ, "CI": "1"}, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    # the viewer gets 5 kHz of the 50 kHz run by default: every 10th sample
    assert np.array_equal(_scalars(rrd, "/control/u_v"), d["u"][::10])
    assert np.allclose(_scalars(rrd, "/error/e_um"), d["e"][::10], atol=1e-12)
    assert np.array_equal(_scalars(rrd, "/theta/theta_theta_2"), -d["t"][::10])
    # the same default blueprint as a live run: the same views
    assert _view_names(rrd) == _view_names(_live_rrd(tmp_path)) >= {
        "Position and reference (µm)", "Tracking error e = y − y_d (µm)", "Control voltage u (V)",
        "Parameter estimates θ̂", "Hysteresis loop: y (up) against u", "Events",
    }


def _view_names(rrd: Path) -> set[str]:
    reader = RrdReader(rrd)
    (bp,) = reader.blueprints()
    names: set[str] = set()
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        for c in rb.schema.names:
            if c.endswith("display_name"):
                names.update(v[0] for v in rb.column(c).to_pylist() if v)
    return names


def _live_rrd(tmp_path: Path) -> Path:
    from piezo_hil.telemetry.rerun_sink import RerunSink

    rrd = tmp_path / "live.rrd"
    rec = Publisher([functools.partial(RerunSink, save=rrd)]).begin_run("live", theta_names=("a",))
    rec.sample(0.0, 0.0, 0.0, None, 0.0, 0.0, (), (0.0,), 0)
    rec.close()
    return rrd


def test_a_cut_off_file_reports_unfinished_and_still_replays(tmp_path: Path) -> None:
    pub = Publisher([functools.partial(McapSink, tmp_path, chunk_size=16 * 1024)], batch_size=256)
    rec = pub.begin_run("cut", theta_names=("a",))
    for i in range(20_000):
        rec.sample(i / FS, float(i), 0.0, None, 0.0, 0.0, (), (0.0,), 0)
    path = Path(rec.close().path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])  # what a writer killed mid-run leaves
    run = load_run(cut)
    assert not run.finished and "not finished" in run.problem
    assert 0 < run.n < 20_000 and np.array_equal(run.u_v, np.arange(run.n, dtype=float))
    with pytest.raises(DataError, match="not finished"):
        load_run(cut, strict=True)
    s = replay_to_rerun(cut, save=tmp_path / "cut.rrd")
    assert s.samples == run.n


def test_report_of_an_open_loop_run_has_no_tracking_metrics(tmp_path: Path) -> None:
    rec = Publisher([functools.partial(McapSink, tmp_path)]).begin_run("identify")
    t = np.arange(5000) / 1e4
    u = 4.5 + 4.5 * np.sin(2 * np.pi * t)
    rec.block(t, u, 1.2 * u)
    summary, figs, m = render_report(rec.close().path, tmp_path / "r")
    assert m is None and "No reference" in summary.read_text()
    assert {p.name for p in figs} == {"trajectory.png", "input.png", "loop.png"}


def test_replay_cli_saves_an_rrd(tmp_path: Path) -> None:
    from piezo_hil.telemetry.replay import main

    path, d = _tracking_run(tmp_path)
    rrd = tmp_path / "cli.rrd"
    assert main([path, "--save", str(rrd), "--max-rate-hz", "50000"]) == 0
    assert np.array_equal(_scalars(rrd, "/control/u_v"), d["u"])
    with pytest.raises(SystemExit):
        main([path])  # no destination


def test_a_phase_restarting_t_at_zero_follows_the_previous_one(tmp_path: Path) -> None:
    """Initialisation (open loop, t 0..1 s) then tracking with t from 0 again, in one run."""
    from mcap.reader import make_reader

    from piezo_hil.telemetry.rerun_sink import RerunSink

    fs = 10_000.0
    rrd = tmp_path / "phases.rrd"
    pub = Publisher([functools.partial(McapSink, tmp_path), functools.partial(RerunSink, save=rrd, max_rate_hz=fs)])
    rec = pub.begin_run("phases", sample_rate_hz=fs)
    t_init = np.arange(10_000) / fs
    rec.block(t_init, np.full(10_000, 1.0), np.full(10_000, 2.0))
    rec.event("phase", "tracking")
    for k in range(5000):
        rec.sample(k / fs, 3.0, 4.0, None, 4.0, 0.0)
    rec.event("phase", "tracking done")
    s = rec.close()
    run = load_run(s.path)
    assert np.array_equal(run.t_s[:10_000], t_init) and np.array_equal(run.t_s[10_000:], np.arange(5000) / fs)
    rt = run.run_time_s
    assert np.allclose(rt, np.arange(15_000) / fs)  # one clock: tracking starts one sample after init
    with open(s.path, "rb") as f:
        log = [m.log_time for _, ch, m in make_reader(f).iter_messages(log_time_order=False) if ch.topic == "/samples"]
    assert log == sorted(log)
    ev = dict(zip([e.message for e in run.events], run.event_log_ns))
    t0 = int(run.run["started_unix_ns"])
    assert (ev["tracking"] - t0) / 1e9 == pytest.approx(0.9999) and (ev["tracking done"] - t0) / 1e9 == pytest.approx(1.4999)
    u = _scalars(rrd, "/control/u_v")  # Rerun's timeline is the run time too: init then tracking
    assert np.array_equal(u, np.concatenate([np.full(10_000, 1.0), np.full(5000, 3.0)]))
