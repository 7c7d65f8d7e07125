"""The real jobs behind the service, on the twin: the service keeps the stage held between jobs.

`init` leaves the bridge holding the bottom of the range (disarmed, its safe output there); a
later `track` through the service
finds it held and initialised, so it does not initialise again; a stop mid-run leaves the
bridge disarmed and the recording valid.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from piezo_hil.cli import default_bridge_factory, main
from piezo_hil.jobs import default_recorder_factory, default_registry
from piezo_hil.service.core import Service
from piezo_hil.service.runner import ServiceRunner

FAST = ["--set", "init.rate_v_per_s=20", "--set", "init.hold_s=0.2", "-q"]


@pytest.fixture
def running(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[ServiceRunner, list[Any]]]:
    monkeypatch.chdir(tmp_path)
    bridges: list[Any] = []

    def factory(url: str, cfg: Any) -> Any:
        bridges.append(default_bridge_factory(url, cfg))
        return bridges[-1]

    svc = Service(registry=default_registry(), bridge_factory=factory, recorder_factory=default_recorder_factory,
                  overrides={"service.state_dir": str(tmp_path / "st"), "service.port": 0,
                             "recording.mcap_dir": str(tmp_path / "runs")})
    runner = ServiceRunner(svc).start()
    yield runner, bridges
    runner.stop()


def _cli(runner: ServiceRunner, *argv: str) -> list[str]:
    return [*argv, "--service", runner.url, "--token-file", str(runner.token_path), "--client-name", "wiring-test"]


def test_track_after_init_reuses_the_held_stage(running: tuple[ServiceRunner, list[Any]],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    runner, bridges = running
    assert main(_cli(runner, "init", *FAST)) == 0
    capsys.readouterr()
    time.sleep(1.5)                                   # idle longer than the watchdog: no harm while disarmed
    assert bridges[0].phase == "configured" and bridges[0].config.safe_v == -2.0   # held at the bottom
    assert runner.service.stage.initialised
    assert main(_cli(runner, "track", *FAST, "--periods", "3")) == 0
    out = capsys.readouterr().out
    assert "track.initialised_first = False" in out   # no second initialisation
    assert len(bridges) == 1                           # one bridge all along
    assert not runner.service.stage.initialised        # tracking moved the stage


def test_a_stop_mid_run_disarms_and_keeps_a_valid_recording(running: tuple[ServiceRunner, list[Any]],
                                                           tmp_path: Path) -> None:
    from piezo_hil.service.client import ServiceClient
    from piezo_hil.telemetry.replay import load_run
    runner, bridges = running
    c = ServiceClient(runner.url, runner.token_path.read_text().strip(), client_name="stopper")
    with c.leased():
        job = c.start("init", {"init.rate_v_per_s": 0.5}, {})      # 44 s of stage time: long enough
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not list((tmp_path / "runs").glob("*_init_*.mcap")):
            time.sleep(0.05)
        time.sleep(0.5)
        c.stop()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and runner.service.status().get("job"):
            time.sleep(0.05)
    assert job["job"] == "init"
    last = runner.service.last_outcome or {}
    assert last.get("status") == "stopped"
    assert bridges[0].phase not in ("armed", "servo") and not runner.service.stage.initialised
    run = load_run(next((tmp_path / "runs").glob("*_init_*.mcap")), strict=True)
    assert run.finished and run.n > 0
    assert any(e.kind == "disarmed" for e in run.events)


def test_a_live_gain_change_reaches_the_running_arc(running: tuple[ServiceRunner, list[Any]],
                                                    tmp_path: Path) -> None:
    from piezo_hil.service.client import ServiceClient
    from piezo_hil.telemetry.replay import load_run
    runner, _bridges = running
    c = ServiceClient(runner.url, runner.token_path.read_text().strip(), client_name="tuner")
    with c.leased():
        job = c.start("track", {"init.rate_v_per_s": 20, "init.hold_s": 0.2, "trajectory.periods": 200}, {})
        deadline = time.monotonic() + 60
        since = 0
        tracking = False
        while time.monotonic() < deadline and not tracking:
            events, since = c.events(since, timeout_s=1.0)
            tracking = any(e.get("kind") == "progress" and "tracking" in str(e.get("message")) for e in events)
        assert tracking
        assert c.live({"controller.k": 9000})["applied"] == {"controller.k": 9000}
        while time.monotonic() < deadline and runner.service.status().get("job"):
            time.sleep(0.05)
    assert (runner.service.last_outcome or {}).get("status") == "ok", runner.service.last_outcome
    assert job["job"] == "track"
    run = load_run(next((tmp_path / "runs").glob("*_track_*.mcap")), strict=True)
    applied = [e for e in run.events if e.message == "live gain change applied"]
    assert applied and applied[0].fields.get("k") == 9000
