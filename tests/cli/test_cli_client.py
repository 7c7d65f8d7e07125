"""The CLI as a client of a running service (`--service URL`), and the progress renderer."""

from __future__ import annotations

import io
import json
import socket
from pathlib import Path
from types import ModuleType
from typing import Any, Iterator

import pytest

from piezo_hil.cli import main
from piezo_hil.progress import ProgressState, TerminalProgress, format_duration
from piezo_hil.service.core import Service
from piezo_hil.service.runner import ServiceRunner


@pytest.fixture
def running(fakes: ModuleType, tmp_path: Path) -> Iterator[tuple[ServiceRunner, list[Any]]]:
    bridges: list[Any] = []

    def factory(url: str, cfg: Any) -> Any:
        bridges.append(fakes.FakeBridge(url))
        return bridges[-1]

    svc = Service(registry=fakes.registry(), bridge_factory=factory,
                  overrides={"service.state_dir": str(tmp_path / "st"), "service.port": 0})
    runner = ServiceRunner(svc).start()
    yield runner, bridges
    runner.stop()


def _cli(runner: ServiceRunner, *argv: str) -> list[str]:
    return [*argv, "--service", runner.url, "--token-file", str(runner.token_path), "--client-name", "cli-test"]


def test_job_through_the_service(running: tuple[ServiceRunner, list[Any]], capsys: pytest.CaptureFixture) -> None:
    runner, bridges = running
    assert main(_cli(runner, "init")) == 0
    cap = capsys.readouterr()
    assert cap.out.splitlines()[0] == "init: ok" and "init.steps = 200" in cap.out
    assert "initialise" in cap.err                                  # progress came through the events
    assert main(_cli(runner, "identify", "--json")) == 0             # the service kept the initialisation
    res = json.loads(capsys.readouterr().out)
    assert res["status"] == "ok" and abs(res["results"]["identify"]["gain_um_per_v"] - 1.2) < 0.05
    assert main(_cli(runner, "client", "state")) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["initialised"] is True and st["model"]
    assert main(_cli(runner, "client", "status")) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["owner"] is None and status["job"] is None and status["last_outcome"]["name"] == "identify"
    assert len(bridges) == 1                                        # one bridge, owned by the service
    auto = ["client", "jobs", "--service", "auto", "--set", f"service.state_dir={runner.service.store.dir}"]
    assert main(auto) == 0                                          # found through service.json
    assert "identify" in capsys.readouterr().out


def test_client_errors_have_codes(running: tuple[ServiceRunner, list[Any]], tmp_path: Path,
                                  capsys: pytest.CaptureFixture) -> None:
    runner, _b = running
    assert main(_cli(runner, "client", "set", "controller.k=8000")) == 7      # no job running: 409
    assert "no job of yours is running" in capsys.readouterr().err
    assert main(_cli(runner, "validate")) == 2                               # not in this build: 501
    assert "not available in this build" in capsys.readouterr().err
    assert main(_cli(runner, "track", "--set", "controller.k=-1")) == 2      # refused by the service's config
    assert "'controller.k'" in capsys.readouterr().err
    assert main(_cli(runner, "identify")) == 6                               # DataError inside the job
    assert "run init first" in capsys.readouterr().err
    bad = tmp_path / "badtoken"
    bad.write_text("nope\n")
    assert main(["client", "status", "--service", runner.url, "--token-file", str(bad)]) == 7
    err = capsys.readouterr().err
    assert "401" in err and err.count("\n") == 1
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["client", "status", "--service", f"http://127.0.0.1:{port}", "--token-file", str(bad)]) == 3
    assert "cannot reach the service" in capsys.readouterr().err
    assert main(["client", "jobs", "--service", "auto", "--set", f"service.state_dir={tmp_path / 'none'}"]) == 3
    assert "no service is running" in capsys.readouterr().err
    assert main(_cli(runner, "track", "--config", "x.toml")) == 2
    assert "--config is read by the service" in capsys.readouterr().err
    assert main(_cli(runner, "client", "stop")) == 0
    assert json.loads(capsys.readouterr().out)["stopped"] is None
    assert main(_cli(runner, "client", "events", "--since", "0")) == 0
    kinds = {json.loads(x)["kind"] for x in capsys.readouterr().out.splitlines()}
    assert {"service", "bridge"} <= kinds


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_plain_progress_lines_with_remaining_time() -> None:
    clk, buf = Clock(), io.StringIO()
    p = TerminalProgress(buf, tty=False, clock=clk)
    p.phase("major loop", total=180.0)
    for i in range(1, 181):
        clk.t += 0.5                                    # 0.5 s of wall time per 1 s of stage time
        p.update(float(i))
    p.finish()
    lines = buf.getvalue().splitlines()
    assert lines[0] == "piezo-hil: major loop: started (180 to do)"
    assert lines[5] == "piezo-hil: major loop: 50%, about 0:45 left"   # 45 s spent, half done
    assert len(lines) == 11 and lines[-1] == "piezo-hil: major loop: done in 1:30"


def test_tty_progress_bar_redraws_in_place() -> None:
    clk, buf = Clock(), io.StringIO()
    p = TerminalProgress(buf, tty=True, clock=clk, min_interval_s=0.1)
    p.phase("track", total=10)
    for i in range(1, 11):
        clk.t += 1.0
        p.update(i, "period %d" % i)
    p.finish()
    text = buf.getvalue()
    assert text.count("\r\x1b[K") == 12 and text.endswith("\n") and text.count("\n") == 1
    assert "[" + "#" * 14 + "." * 14 + "]  50.0%  0:05 left  period 5" in text
    assert "100.0%  0:00 left" in text


def test_progress_state_throttles_events_for_the_service() -> None:
    clk, seen = Clock(), []
    ps = ProgressState(seen.append, min_interval_s=1.0, clock=clk)
    ps.phase("init", total=100)
    for i in range(1, 101):
        clk.t += 0.1
        ps.update(i)
    ps.finish()
    assert seen[0]["phase"] == "init" and seen[-1]["fraction"] == 1.0
    assert 9 <= len(seen) <= 13                           # one per second of wall time, not one per update
    assert ps.snapshot()["done"] == 100
    assert format_duration(3725) == "1:02:05" and format_duration(None) == "--:--"


def test_a_killed_client_is_noticed_by_its_dropped_stream(fakes: ModuleType, tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time
    bridges: list[Any] = []
    reg = fakes.registry()

    def slow_init(ctx: Any) -> Any:
        ctx.args.update(steps=1_000_000, step_s=0.001)
        return fakes.init_job(ctx)

    reg.register("init", slow_init)
    svc = Service(registry=reg, bridge_factory=lambda u, c: bridges.append(fakes.FakeBridge(u)) or bridges[-1],
                  overrides={"service.state_dir": str(tmp_path / "st"), "service.port": 0, "service.lease_s": 600})
    runner = ServiceRunner(svc).start()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])}
    proc = subprocess.Popen([sys.executable, "-m", "piezo_hil", "init", "-q", "--service", runner.url,
                             "--token-file", str(runner.token_path), "--client-name", "doomed"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60                      # a hang guard, not a measurement
        while (svc.status()["job"] or {}).get("job") != "init":
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        job_id = svc.status()["job"]["job_id"]
        proc.send_signal(signal.SIGKILL)                      # no chance to stop or release
        proc.wait()
        while (svc.last_outcome or {}).get("job_id") != job_id:
            assert time.monotonic() < deadline, "the service did not notice the dead client"
            time.sleep(0.02)
        out = svc.last_outcome
        # noticed through the dropped event stream, long before the 600 s lease could expire
        assert out["status"] == "stopped" and "connection of client 'doomed' dropped" in out["stop_reason"]
        assert not bridges[0].armed and "disarm(armed=True)" in bridges[0].calls
        assert svc.status()["owner"] is None                  # the stage is free again
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        runner.stop()
