"""A scripted new-user session: every --help, the happy path, and every kind of bad input."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from piezo_hil.cli import EXIT_CODES, build_parser, main
from piezo_hil.config import load_config
from piezo_hil.errors import BridgeConnectionError

ROOT = Path(__file__).parents[2]
CLI_FAKE = ROOT / "tests" / "service" / "cli_fake.py"


def _subparsers(p: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    out = [(prefix, p)]
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                out += _subparsers(sp, prefix + (name,))
    return out


ALL_COMMANDS = [cmd for cmd, _p in _subparsers(build_parser())]


@pytest.mark.parametrize("cmd", ALL_COMMANDS, ids=lambda c: " ".join(c) or "top")
def test_every_help_works_and_explains_every_option(cmd: tuple[str, ...], capsys: pytest.CaptureFixture) -> None:
    assert main([*cmd, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: piezo-hil {' '.join(cmd)}".rstrip())
    assert "exit codes:" in out
    parser = dict(_subparsers(build_parser()))[cmd]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            assert all(c.help for c in action._choices_actions), cmd
            continue
        assert action.help, (cmd, action.dest)
        for opt in action.option_strings:
            assert opt in out


def test_version_and_no_command(capsys: pytest.CaptureFixture) -> None:
    assert main(["--version"]) == 0
    assert "piezo-hil 0.1.0" in capsys.readouterr().out
    assert main([]) == 2
    err = capsys.readouterr().err
    assert err.startswith("piezo-hil: error: ") and err.count("\n") == 1


def _run(argv: list[str], fakes: ModuleType, capsys: pytest.CaptureFixture, *, reg: Any = None,
         factory: Any = None) -> tuple[int, str, str, list[Any], Any]:
    bridges: list[Any] = []
    recs = fakes.RecorderFactory()

    def default_factory(url: str, cfg: Any) -> Any:
        b = fakes.FakeBridge(url, safe_v=cfg.stage.safe_v)
        bridges.append(b)
        return b

    rc = main(argv, registry=reg or fakes.registry(), bridge_factory=factory or default_factory,
              recorder_factory=recs)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err, bridges, recs


def test_happy_path_run_on_the_fake_bench(fakes: ModuleType, capsys: pytest.CaptureFixture) -> None:
    rc, out, err, bridges, recs = _run(["run", "--frequency", "5", "--set", "controller.k=8000"], fakes, capsys)
    assert rc == 0, err
    assert out.splitlines()[0] == "run: ok"
    assert "identify.gain_um_per_v = 1.19" in out and "track.final_k = 8000.0" in out
    assert "piezo-hil: initialise: started" in err and "piezo-hil: track: done in" in err
    assert "50%, about" in err                                # non-TTY progress: plain lines with time left
    b = bridges[0]
    assert b.url == "twin://" and b.closed and not b.armed and b.calls[-2:] == ["disarm(armed=True)", "close"]
    assert [r.name for r in recs.made] == ["init", "identify", "track"] and all(r.closed for r in recs.made)


def test_json_result_and_bridge_flag(fakes: ModuleType, capsys: pytest.CaptureFixture) -> None:
    rc, out, _err, bridges, _r = _run(["init", "-q", "--json", "--bridge", "socket://127.0.0.1:5000"], fakes, capsys)
    assert rc == 0 and bridges[0].url == "socket://127.0.0.1:5000"
    res = json.loads(out)
    assert res["status"] == "ok" and res["results"]["init"]["steps"] == 200


@pytest.mark.parametrize("argv, code, needle", [
    (["validate"], 2, "job 'validate' is not available in this build"),
    (["twin", "inspect"], 2, "not available in this build"),
    (["report", "x.mcap"], 2, "not available in this build"),
    (["identify", "-q"], 6, "run init first"),
    (["bench", "-q"], 5, "WATCHDOG"),
    (["track", "--set", "controller.kk=1"], 2, "unknown config key 'controller.kk' (from command line)"),
    (["track", "--set", "controller.k=-3"], 2, "'controller.k' (from command line): -3 is out of range"),
    (["track", "--set", "trajectory.periods=many"], 2, "must be an integer"),
    (["track", "--set", "controller.k"], 2, "expected KEY=VALUE"),
    (["track", "--amplitude", "8"], 2, "beyond the 12 µm travel"),
    (["track", "--frequency", "fast"], 2, "invalid float value"),
    (["track", "--controller", "lqr"], 2, "invalid choice"),
    (["track", "--nonsense"], 2, "unrecognized arguments"),
    (["track", "--rerun", "tv"], 2, "--rerun"),
    (["frobnicate"], 2, "invalid choice"),
    (["config", "--config", "/nonexistent/x.toml"], 2, "cannot read config file"),
    (["client", "status"], 2, "need --service URL"),
])
def test_bad_input_gives_one_line_and_a_meaningful_code(argv: list[str], code: int, needle: str, fakes: ModuleType,
                                                       capsys: pytest.CaptureFixture) -> None:
    reg = fakes.registry(with_track=True)
    rc, out, err, bridges, _r = _run(argv, fakes, capsys, reg=reg)
    assert rc == code, (rc, err)
    assert err.startswith("piezo-hil: error: ") and err.count("\n") == 1, err
    assert needle in err, err
    for b in bridges:                                       # whatever failed, the stage was left safe
        assert not b.armed and b.closed


def test_bad_config_file_is_named(tmp_path: Path, fakes: ModuleType, capsys: pytest.CaptureFixture) -> None:
    p = tmp_path / "bench.toml"
    p.write_text('[trajectory]\nkind = "spiral"\n')
    rc, out, err, bridges, _ = _run(["track", "-c", str(p)], fakes, capsys)
    assert rc == 2 and bridges == [] and out == ""
    assert f"'trajectory.kind' (from {p})" in err and "pseudo_triangle" in err


def test_connection_errors_exit_3(fakes: ModuleType, capsys: pytest.CaptureFixture) -> None:
    def refuse(url: str, cfg: Any) -> Any:
        raise BridgeConnectionError(f"cannot open {url}: no such device")

    rc, _o, err, _b, _r = _run(["init", "--bridge", "serial:///dev/nothing"], fakes, capsys, factory=refuse)
    assert rc == 3 and "cannot open serial:///dev/nothing" in err


def test_not_wired_track_is_refused_before_the_bridge_opens(fakes: ModuleType, capsys: pytest.CaptureFixture) -> None:
    rc, _o, err, bridges, _r = _run(["run"], fakes, capsys, reg=fakes.registry(with_track=False))
    assert rc == 2 and "job 'run' (needs track) is not available in this build" in err and bridges == []


def test_effective_config_prints_and_reloads(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["config", "--controller", "arc_harmonic_time", "--set", "controller.k=9000", "--amplitude", "2"]) == 0
    text = capsys.readouterr().out
    p = tmp_path / "eff.toml"
    p.write_text(text)
    c = load_config(p)
    assert c.controller.type == "arc_harmonic_time" and c.controller.k == 9000 and c.trajectory.amplitude_um == 2
    assert c.controller.harmonics == [1, 3, 5] and c.rates.servo_hz == 10_000
    assert main(["config", "--keys"]) == 0
    keys = capsys.readouterr().out
    assert "controller.epsilon" in keys and "one of sine, profile" in keys


def test_exit_codes_are_documented() -> None:
    doc = (ROOT / "docs" / "cli.md").read_text()
    for code in EXIT_CODES:
        assert f"| {code} |" in doc


def _spawn(tmp_path: Path, *argv: str) -> tuple[subprocess.Popen[str], Path]:
    log = tmp_path / "log.jsonl"
    log.touch()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HIL_FAKE_SLOW": "1"}
    proc = subprocess.Popen([sys.executable, str(CLI_FAKE), str(log), *argv], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    return proc, log


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_mid_job_disarms_and_closes(sig: int, code: int, tmp_path: Path) -> None:
    proc, log = _spawn(tmp_path, "init")
    try:
        deadline = time.monotonic() + 30
        while '"arm"' not in log.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        time.sleep(0.1)
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, err
    assert err.strip().splitlines()[-1].startswith("piezo-hil: error: init: ")
    events = [json.loads(x) for x in log.read_text().splitlines()]
    names = [e.get("bridge") or e.get("rec_event") or ("rec_close" if "rec_close" in e else "?") for e in events]
    assert names[0] == "arm" and "disarm(armed=True)" in names and names[-1] == "close"
    assert names.index("disarm(armed=True)") < names.index("rec_close")


def test_every_config_key_is_in_the_docs() -> None:
    from piezo_hil.config import describe_keys
    doc = (ROOT / "docs" / "cli.md").read_text()
    missing = [k for k, _d, _t in describe_keys() if f"| `{k}` |" not in doc]
    assert missing == []


def test_serve_fails_fast_without_a_bridge(tmp_path: Path, fakes: ModuleType, capsys: pytest.CaptureFixture) -> None:
    def refuse(url: str, cfg: Any) -> Any:
        raise BridgeConnectionError(f"cannot open {url}: connection refused")

    rc, _o, err, _b, _r = _run(["serve", "--state-dir", str(tmp_path / "s"), "--port", "0",
                                "--bridge", "socket://127.0.0.1:1"], fakes, capsys, factory=refuse)
    assert rc == 3 and err.strip() == "piezo-hil: error: cannot open socket://127.0.0.1:1: connection refused"
    assert not (tmp_path / "s" / "token").exists()
    rc, _o, err, _b, _r = _run(["serve", "--state-dir", str(tmp_path / "s"), "--lease-s", "-1"], fakes, capsys)
    assert rc == 2 and "'service.lease_s'" in err
