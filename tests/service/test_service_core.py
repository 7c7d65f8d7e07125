"""The service over its HTTP API: token, ownership, stop, live changes, lease expiry, stale state."""

from __future__ import annotations

import json
import os
import stat
import time
from pathlib import Path
from types import ModuleType
from typing import Any, Iterator

import pytest

from piezo_hil.errors import ConfigError
from piezo_hil.jobs import NotAvailable
from piezo_hil.service.client import ServiceClient, ServiceRefused
from piezo_hil.service.core import Service
from piezo_hil.service.runner import ServiceRunner


class Harness:
    def __init__(self, fakes: ModuleType, state_dir: Path, lease_s: float = 60.0) -> None:
        self.bridges: list[Any] = []
        self.recorders = fakes.RecorderFactory()

        def factory(url: str, cfg: Any) -> Any:
            b = fakes.FakeBridge(url, safe_v=cfg.stage.safe_v)
            self.bridges.append(b)
            return b

        self.service = Service(registry=fakes.registry(), bridge_factory=factory,
                               overrides={"service.state_dir": str(state_dir), "service.lease_s": lease_s,
                                          "service.port": 0, "service.stop_timeout_s": 5.0},
                               recorder_factory=self.recorders)
        self.runner = ServiceRunner(self.service).start()
        self.token = self.runner.token_path.read_text().strip()

    def client(self, name: str, token: str | None = None) -> ServiceClient:
        return ServiceClient(self.runner.url, self.token if token is None else token, client_name=name)

    def wait_outcome(self, c: ServiceClient, job_id: str, timeout_s: float = 20.0) -> dict[str, Any]:
        since, deadline = 0, time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            events, since = c.events(since, timeout_s=1.0)
            for e in events:
                if e["kind"] == "outcome" and e.get("job_id") == job_id:
                    return e
        raise AssertionError(f"no outcome for {job_id}")

    def wait_progress(self, c: ServiceClient, job_id: str, fraction: float) -> None:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            job = c.status()["job"]
            p = (job or {}).get("progress") or {}
            if job and job["job_id"] == job_id and (p.get("fraction") or 0) >= fraction:
                return
            time.sleep(0.02)
        raise AssertionError("job made no progress")


@pytest.fixture
def svc(fakes: ModuleType, tmp_path: Path) -> Iterator[Harness]:
    h = Harness(fakes, tmp_path / "state")
    yield h
    h.runner.stop("test over")


def raw(h: Harness, method: str, path: str, token: str | None, body: bytes | None = None) -> tuple[int, dict]:
    import urllib.error
    import urllib.request
    req = urllib.request.Request(h.runner.url + path, data=body, method=method)
    if token is not None:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_token_file_is_private_and_requests_without_it_are_refused(svc: Harness) -> None:
    mode = stat.S_IMODE(os.stat(svc.runner.token_path).st_mode)
    assert mode == 0o600
    assert stat.S_IMODE(os.stat(svc.service.store.dir).st_mode) == 0o700
    assert raw(svc, "GET", "/v1/status", None)[0] == 401
    code, body = raw(svc, "GET", "/v1/status", "not-the-token")
    assert code == 401 and "token" in body["error"]
    with pytest.raises(ServiceRefused) as ei:
        svc.client("x", token="wrong").status()
    assert ei.value.status == 401
    assert raw(svc, "GET", "/v1/status", svc.token)[0] == 200
    assert svc.runner.url.startswith("http://127.0.0.1:")


def test_anything_else_is_refused(svc: Harness) -> None:
    assert raw(svc, "GET", "/v1/nothing", svc.token)[0] == 404
    assert raw(svc, "GET", "/", svc.token)[0] == 404
    code, body = raw(svc, "DELETE", "/v1/status", svc.token)
    assert code == 405 and "GET" in body["error"]
    assert raw(svc, "PUT", "/v1/stop", svc.token)[0] == 405
    assert raw(svc, "POST", "/v1/lease", svc.token, b"{not json")[0] == 400
    assert raw(svc, "POST", "/v1/lease", svc.token, b"[1, 2]")[0] == 400
    code, body = raw(svc, "POST", "/v1/jobs/init", svc.token, b"{}")
    assert code == 403 and "lease" in body["error"]


def test_second_client_is_refused_while_the_first_drives(svc: Harness) -> None:
    a, b = svc.client("alice"), svc.client("bob")
    a.acquire()
    with pytest.raises(ServiceRefused) as ei:
        b.acquire()
    assert ei.value.status == 409 and "alice" in str(ei.value)
    job = a.start("init", args={"steps": 400, "step_s": 0.005})
    with pytest.raises(ServiceRefused) as ei:
        b.start("init")                      # no lease at all
    assert ei.value.status == 403
    b.lease = "0" * 32                       # a forged lease
    with pytest.raises(ServiceRefused) as ei:
        b.start("init")
    assert ei.value.status == 403 and "alice" in str(ei.value)
    with pytest.raises(ServiceRefused) as ei:
        a.start("identify")                  # the owner, but one job at a time
    assert ei.value.status == 409
    status = b.status()                      # anyone with the token may look
    assert status["owner"]["client"] == "alice" and status["job"]["job"] == "init"
    out = svc.wait_outcome(a, job["job_id"])
    assert out["status"] == "ok"
    a.release()
    b.lease = None
    b.acquire()                              # free again
    b.release()


def test_stop_mid_run_disarms_then_closes_the_recording(svc: Harness) -> None:
    a, b = svc.client("alice"), svc.client("bob")
    a.acquire()
    job = a.start("init", args={"steps": 5000, "step_s": 0.002})
    svc.wait_progress(a, job["job_id"], 0.02)
    assert b.stop()["stopped"] == job["job_id"]          # stop needs no lease: safety first
    out = svc.wait_outcome(a, job["job_id"])
    assert out["status"] == "stopped" and out["error_type"] == "JobStopped"
    assert "bob" in out["stop_reason"]
    bridge = svc.bridges[0]
    assert "disarm(armed=True)" in bridge.calls and not bridge.armed and bridge.u_v == 0.0
    rec = svc.recorders.made[-1]
    assert rec.closed and 0 < rec.samples < 5000
    assert rec.events[-1][0] == "disarmed"                  # disarm recorded before the close
    assert out["recordings"] == [{"path": "mem://init", "samples": rec.samples}]
    st = a.state()
    assert st["initialised"] is False and "stopped" in st["stale_reason"]
    a.release()


def test_live_gain_change_inside_bounds_is_applied_outside_refused(svc: Harness) -> None:
    a = svc.client("alice")
    a.acquire()
    with pytest.raises(ServiceRefused) as ei:
        a.live({"controller.k": 8000})                       # nothing running
    assert ei.value.status == 409
    job = a.start("track", args={"steps": 3000, "step_s": 0.001})
    svc.wait_progress(a, job["job_id"], 0.01)
    r = a.live({"controller.k": 8000})
    assert r["applied"] == {"controller.k": 8000.0}
    for bad, needle in (({"controller.k": 90_000}, "allowed [1000, 20000]"),
                        ({"trajectory.amplitude_um": 7.0}, "travel"),
                        ({"controller.theta0": [1, 2, 3, 4]}, "cannot be changed live")):
        with pytest.raises(ConfigError) as ce:
            a.live(bad)
        assert needle in str(ce.value)
    with pytest.raises(ServiceRefused):
        svc.client("bob").live({"controller.k": 9000})       # not the owner
    out = svc.wait_outcome(a, job["job_id"])
    assert out["status"] == "ok"
    res = out["results"]["track"]
    assert res["k_applied"] == [8000.0] and res["final_k"] == 8000.0   # the job saw it, and only it
    a.release()


def test_lease_expiry_stops_the_job_and_disarms(fakes: ModuleType, tmp_path: Path) -> None:
    h = Harness(fakes, tmp_path / "state", lease_s=0.4)
    try:
        a = h.client("crashy")
        a.acquire()                               # and never renews: a crashed client
        job = a.start("init", args={"steps": 100_000, "step_s": 0.001})
        out = h.wait_outcome(h.client("observer"), job["job_id"])
        assert out["status"] == "stopped" and "expired" in out["stop_reason"]
        assert "disarm(armed=True)" in h.bridges[0].calls and not h.bridges[0].armed
        assert h.recorders.made[-1].closed
        with pytest.raises(ServiceRefused):
            a.renew()
    finally:
        h.runner.stop()


def test_restart_finds_the_state_stale(fakes: ModuleType, tmp_path: Path) -> None:
    h = Harness(fakes, tmp_path / "state")
    a = h.client("alice")
    with a.leased():
        out = h.wait_outcome(a, a.start("init", args={"steps": 50})["job_id"])
        assert out["status"] == "ok"
        out = h.wait_outcome(a, a.start("identify")["job_id"])
        assert out["status"] == "ok"
    st = a.state()
    assert st["initialised"] is True and st["model"]["gain_um_per_v"] == pytest.approx(1.2, rel=0.05)
    boot1 = st["boot_id"]
    saved = json.loads((tmp_path / "state" / "state.json").read_text())
    assert saved["boot_id"] == boot1 and saved["stage"]["initialised"] is True
    h.service.store.save(h.service.stage, None)          # as if the process died here, no clean shutdown
    h.runner._server.shutdown()  # type: ignore[union-attr]
    h.runner._server.server_close()  # type: ignore[union-attr]

    h2 = Harness(fakes, tmp_path / "state")
    try:
        st2 = h2.client("alice").state()
        assert st2["boot_id"] != boot1 and st2["stale_at_boot"] is True and st2["previous_boot_id"] == boot1
        assert st2["initialised"] is False and st2["hysteresis_memory"] is None
        assert "restarted" in st2["stale_reason"] and "run init" in st2["stale_reason"]
        assert st2["model"]["gain_um_per_v"] == pytest.approx(1.2, rel=0.05)   # the model describes the stage
        c = h2.client("alice")
        with c.leased():
            out = h2.wait_outcome(c, c.start("identify")["job_id"])
        assert out["status"] == "failed" and "run init first" in out["error"]
    finally:
        h2.runner.stop()


def test_jobs_not_in_this_build_are_refused(svc: Harness) -> None:
    a = svc.client("alice")
    jobs = {j["name"]: j for j in a.jobs()["jobs"]}
    assert jobs["init"]["available"] and not jobs["validate"]["available"]
    assert jobs["run"]["available"] and jobs["run"]["steps"] == ["init", "identify", "track"]
    with a.leased():
        with pytest.raises(NotAvailable, match="validate"):
            a.start("validate")
        with pytest.raises(Exception, match="unknown job"):
            a.start("nosuchjob")
        with pytest.raises(ConfigError, match="controller.k"):
            a.start("track", overrides={"controller.k": -1})
        with pytest.raises(ConfigError, match="bridge.url"):
            a.start("track", overrides={"bridge.url": "socket://127.0.0.1:1"})


def test_run_sequence_carries_state_and_records_each_step(svc: Harness) -> None:
    a = svc.client("alice")
    with a.leased():
        out = svc.wait_outcome(a, a.start("run", {"trajectory.frequency_hz": 5.0}, {"steps": 2000})["job_id"])
    assert out["status"] == "ok", out
    assert list(out["results"]) == ["init", "identify", "track"]
    assert out["results"]["identify"]["gain_um_per_v"] == pytest.approx(1.2, rel=0.05)
    assert out["results"]["track"]["rms_um"] < 0.3      # from -2.4 µm (init's bottom) onto a 2.4 µm sine
    assert [r.name for r in svc.recorders.made] == ["init", "identify", "track"]
    assert all(r.closed for r in svc.recorders.made)
    st = a.state()
    assert st["initialised"] is True and st["model"] is not None


def test_shutdown_disarms_and_removes_the_token(fakes: ModuleType, tmp_path: Path) -> None:
    h = Harness(fakes, tmp_path / "state")
    a = h.client("alice")
    a.acquire()
    job = a.start("init", args={"steps": 100_000, "step_s": 0.001})
    h.wait_progress(a, job["job_id"], 0.0001)
    h.runner.stop("test shutdown")
    b = h.bridges[0]
    assert "disarm(armed=True)" in b.calls and b.closed and not b.armed
    assert h.recorders.made[-1].closed
    assert not h.runner.token_path.exists()
    saved = json.loads((tmp_path / "state" / "state.json").read_text())
    assert saved["stage"]["initialised"] is False and saved["last_job"]["status"] == "stopped"


def test_the_config_file_is_read_once(fakes: ModuleType, tmp_path: Path) -> None:
    p = tmp_path / "bench.toml"
    p.write_text(f'[controller]\nk = 7500\n[service]\nstate_dir = "{tmp_path / "st"}"\nport = 0\n')
    svc = Service(registry=fakes.registry(), bridge_factory=lambda u, c: fakes.FakeBridge(u), config_path=str(p))
    p.write_text("[controller]\nk = -1\n")                          # edited under a running service
    lease = svc.acquire("alice")["lease"]
    with pytest.raises(ConfigError, match=r"'controller.kk' \(from job request\)"):
        svc.start(lease, "track", {"controller.kk": 1})
    started = svc.start(lease, "track", {"trajectory.amplitude_um": 1.0}, {"steps": 10})
    assert started["config"]["controller"]["k"] == 7500 and started["config"]["trajectory"]["amplitude_um"] == 1.0
    svc.shutdown("test over")


def test_event_stream_and_its_drop_counts_as_a_crash(svc: Harness) -> None:
    import socket
    from urllib.parse import urlsplit
    a = svc.client("alice")
    lease = a.acquire()["lease"]
    u = urlsplit(svc.runner.url)
    sock = socket.create_connection((u.hostname, u.port), timeout=10)
    sock.sendall(f"GET /v1/events/stream?since=0 HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {svc.token}\r\n"
                 f"X-Piezo-Lease: {lease}\r\n\r\n".encode())
    f = sock.makefile("rb")
    head = [f.readline().decode()]
    while head[-1] not in ("\r\n", ""):
        head.append(f.readline().decode())
    assert head[0].startswith("HTTP/1.1 200") and "Content-Type: text/event-stream\r\n" in head
    job = a.start("init", args={"steps": 100_000, "step_s": 0.001})
    seen: list[str] = []
    while not any(f'"job_id": "{job["job_id"]}"' in x for x in seen if x.startswith("data:")):
        seen.append(f.readline().decode())
    assert any(x.startswith("event: lease") for x in seen)
    f.close()
    sock.close()                                         # the client process dies
    out = svc.wait_outcome(svc.client("observer"), job["job_id"])
    assert out["status"] == "stopped" and "connection of client 'alice' dropped" in out["stop_reason"]
    assert "disarm(armed=True)" in svc.bridges[0].calls
    code, _ = raw(svc, "GET", "/v1/events/stream", "bad")
    assert code == 401


def test_idle_armed_bridge_is_kept_alive_between_jobs(fakes: ModuleType, tmp_path: Path) -> None:
    clock = [0.0]
    bridges: list[Any] = []

    def factory(url: str, cfg: Any) -> Any:
        b = fakes.FakeBridge(url, watchdog_s=cfg.bridge.watchdog_s)
        b.clock = lambda: clock[0]                         # the watchdog on the test's clock
        bridges.append(b)
        return b

    svc = Service(registry=fakes.registry(), bridge_factory=factory, clock=lambda: clock[0],
                  overrides={"service.state_dir": str(tmp_path / "st"), "bridge.watchdog_s": 0.2})
    lease = svc.acquire("alice")["lease"]
    job = svc.start(lease, "init", args={"steps": 50})
    svc._job.thread.join(10)  # type: ignore[union-attr]
    assert svc.last_outcome and svc.last_outcome["status"] == "ok" and svc.stage.initialised
    b = bridges[0]
    for _ in range(100):                                   # 5 s of idle time, ticks every 50 ms
        clock[0] += 0.05
        svc.tick()
        svc.renew(lease)
    assert b.armed and "fault WATCHDOG" not in b.calls and b.status_calls >= 50   # every 50 ms or 100 ms
    assert svc.stage.initialised                           # the held stage keeps its initialisation
    clock[0] += 0.3                                        # a stall longer than the watchdog
    svc.tick()
    assert "fault WATCHDOG" in b.calls and not b.armed
    assert not svc.stage.initialised and "went safe while idle" in (svc.stage.stale_reason or "")
    assert job["job"] == "init"
    svc.shutdown("test over")


def test_bridge_errors_behind_the_service_keep_their_family(fakes: ModuleType, tmp_path: Path) -> None:
    from piezo_hil.errors import BridgeConnectionError

    calls = [0]

    def flaky(url: str, cfg: Any) -> Any:
        calls[0] += 1
        raise BridgeConnectionError(f"cannot open {url}: device unplugged")

    svc = Service(registry=fakes.registry(), bridge_factory=flaky,
                  overrides={"service.state_dir": str(tmp_path / "st"), "service.port": 0})
    runner = ServiceRunner(svc).start()
    try:
        c = ServiceClient(runner.url, runner.token, client_name="a")
        with c.leased():
            with pytest.raises(BridgeConnectionError, match="device unplugged"):
                c.start("init")
            c.lease = c.lease + "é"                       # odd bytes in a header are refused, not a crash
            with pytest.raises(ServiceRefused) as ei:
                c.renew()
            assert ei.value.status == 403
            c.lease = c.lease[:-1]
        assert calls[0] == 1 and svc.status()["job"] is None
    finally:
        runner.stop()
