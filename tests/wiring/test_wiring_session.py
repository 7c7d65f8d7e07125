"""A new user's session on the twin: every subcommand's --help, then the happy path of each,
with short settings (fast ramps, few periods) so that the whole session takes well under a minute.

The commands run in process (``piezo_hil.cli.main``) in a fresh directory, with the real
registry, the real twin:// bridge and the real telemetry recorder, as ``scripts/run`` would.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from piezo_hil.cli import main

ROOT = Path(__file__).resolve().parents[2]

# faster than the thesis (0.1 V/s ramps, 10 s hold), same procedure
FAST = ["--set", "init.rate_v_per_s=20", "--set", "init.hold_s=0.2", "--set", "identify.rate_v_per_s=5", "-q"]

HELP = [["--help"], ["init", "--help"], ["identify", "--help"], ["validate", "--help"], ["feedforward", "--help"],
        ["track", "--help"], ["run", "--help"], ["bench", "--help"], ["report", "--help"], ["replay", "--help"],
        ["twin", "--help"], ["twin", "serve", "--help"], ["twin", "inspect", "--help"], ["serve", "--help"],
        ["config", "--help"], ["client", "--help"], ["client", "status", "--help"], ["client", "set", "--help"]]


@pytest.mark.parametrize("argv", HELP, ids=lambda a: " ".join(a))
def test_every_help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "usage: piezo-hil" in out and "exit codes:" in out


def _mcaps(d: Path, name: str) -> list[Path]:
    return sorted(d.glob(f"*_{name}_*.mcap"))


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`piezo-hil run` once, in a fresh directory; later tests use its recordings and model."""
    d = tmp_path_factory.mktemp("user")
    old = os.getcwd()
    os.chdir(d)
    try:
        assert main(["run", *FAST, "--periods", "4"]) == 0
    finally:
        os.chdir(old)
    return d


def test_run_writes_valid_recordings_and_the_model(session: Path) -> None:
    from piezo_hil.models.dahl import load_model
    from piezo_hil.telemetry.replay import load_run
    runs = session / "runs"
    for step in ("init", "identify", "track"):
        assert len(_mcaps(runs, step)) == 1, step
    track = load_run(_mcaps(runs, "track")[0], strict=True)     # strict: a footer and a summary
    assert track.finished and track.summary is not None and track.summary["lost"] == 0
    servo = 4 * 500                                              # 4 periods of 100 Hz at 50 kHz
    assert track.n > servo
    tail = track.columns["y_um"][-servo:]
    yd = track.columns["yd_um"][-servo:]
    assert np.all(np.isfinite(tail)) and np.ptp(yd) == pytest.approx(2.4, rel=0.05)
    assert np.max(np.abs(tail - yd)) < 0.2                       # tracking, not drifting
    assert {"theta1", "theta4"} <= set(track.layout.theta_names)
    model = load_model(session / ".piezo-hil" / "model.dahl.json")
    assert 1.5 < model.params.k < 3.0                            # µm/V, near the thesis's 1.96


def test_identify_from_the_recorded_loop_needs_no_bridge(session: Path, monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(session)
    rec = _mcaps(session / "runs", "identify")[0]
    # an unreachable bridge URL proves no bridge is opened
    rc = main(["identify", "--from", str(rec), "--bridge", "socket://127.0.0.1:1", "--no-mcap", "-q",
               "--set", "identify.model_file=from-file.json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "identify.param_k_um_per_v" in out and (session / "from-file.json").exists()


def test_report_and_replay_of_the_tracking_run(session: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(session)
    track = _mcaps(session / "runs", "track")[0]
    assert main(["report", str(track), "-o", "rep", "-q"]) == 0
    assert (session / "rep" / "summary.md").exists() and list((session / "rep").glob("*.png"))
    assert main(["replay", str(track), "--rerun", "save:replay.rrd", "-q"]) == 0
    assert (session / "replay.rrd").stat().st_size > 1000
    out = capsys.readouterr().out
    assert "replay: ok" in out


@pytest.mark.parametrize("controller", ["arc_dahl", "arc_harmonic_time", "pid", "smc"])
def test_track_with_each_controller(controller: str, session: Path, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(session)       # arc_dahl and smc use the model `run` identified
    rc = main(["track", "--controller", controller, *FAST, "--periods", "3", "--no-mcap", "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    import json
    res = json.loads(out)["results"]["track"]
    assert res["controller"] == controller and res["ticks"] > 0
    assert np.isfinite(res["measured_L2_nm"]) and res["measured_L2_nm"] < 500


def test_init_validate_feedforward(session: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(session)
    slow = ["--set", "rates.stream_hz=2000"]          # open loop only: any rate will do
    assert main(["init", *FAST, *slow, "--no-mcap"]) == 0
    slow = []                                          # validate and feedforward: 1 kHz by default
    assert "init.y_top_um" in capsys.readouterr().out
    assert main(["validate", *FAST, *slow, "--experiments", "first-order-ascending", "--no-mcap"]) == 0
    out = capsys.readouterr().out
    after = float(out.split("first-order-ascending_after_pct = ")[1].split()[0])
    before = float(out.split("first-order-ascending_before_pct = ")[1].split()[0])
    assert after < before / 3                          # the model compensates most of the hysteresis
    assert main(["feedforward", *FAST, *slow, "--set", "feedforward.speeds_um_s=[20.0]",
                 "--set", "feedforward.span_um=4", "--no-mcap"]) == 0
    assert "20um_s_max_error_um" in capsys.readouterr().out


def test_a_command_needing_the_model_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["validate", "-q", "--no-mcap"]) == 6
    err = capsys.readouterr().err
    assert "no identified hysteresis model: run `piezo-hil identify` first" in err and err.count("\n") == 1


def test_twin_inspect(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["twin", "inspect", "-q"]) == 0
    out = capsys.readouterr().out
    at7 = float(out.split("loop_at_7V_um = ")[1].split()[0])
    at_m2 = float(out.split("loop_at_-2V_um = ")[1].split()[0])
    assert 12 < at7 - at_m2 < 16                       # the thesis's 14 µm loop (bench facts, target 2)


def test_bench_one_row_shortened(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    rc = main(["bench", "--rows", "Table 3.1) | ARC", "--set", "init.rate_v_per_s=20", "--set", "init.hold_s=0.2",
               "--periods", "4", "--out", "results.md", "-q"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "50.4 / 7.08 / 10.3" in out                 # the thesis's figures beside ours
    md = (tmp_path / "results.md").read_text()
    assert "| 2.4 um 100 Hz sine, 50 kHz (Table 3.1) | ARC, thesis's settings (§3.4.1) |" in md and "noise floor" in md
    assert "| 2.4 um 100 Hz sine, 50 kHz (Table 3.1) | ARC, identified θ̂(0) |" in md


def test_twin_serve_answers_a_bridge_and_stops_on_sigterm(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "piezo_hil", "twin", "serve", "--tcp", "0", "-q"], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert p.stdout is not None
        port = int(p.stdout.readline().strip())
        from piezo_hil.hal import open_bridge
        b = open_bridge(f"socket://127.0.0.1:{port}")
        assert b.info.has_truth
        b.close()
    finally:
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=20)
    assert rc == 143                                    # terminated, as the exit codes say


def test_track_streams_to_rerun_and_mcap(session: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(session)
    rc = main(["track", *FAST, "--periods", "3", "--rerun", "save:live.rrd", "--mcap-dir", "live"])
    assert rc == 0, capsys.readouterr().err
    assert (session / "live.rrd").stat().st_size > 1000
    assert len(list((session / "live").glob("*_track_*.mcap"))) == 1
