"""The job runner: cleanup order and guarantees that the CLI and the service rely on."""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import Any

import pytest

from piezo_hil.config import load_config
from piezo_hil.errors import BridgeConnectionError, TrajectoryError
from piezo_hil.jobs import JobContext, JobRegistry, NotAvailable, StageState, UnknownJob, run_job


@dataclass
class Summary:
    path: str
    samples: int


class ClosingFails:
    def event(self, kind: str, message: str, **f: Any) -> None:
        pass

    def close(self) -> Any:
        raise OSError("disk full")


def test_sequence_stops_at_the_failing_step_and_leaves_the_stage_safe(fakes: ModuleType) -> None:
    reg = JobRegistry()
    ran: list[str] = []

    def ok(ctx: JobContext) -> dict[str, Any]:
        ran.append(ctx.name)
        ctx.bridge.arm()
        ctx.state.mark_initialised({"r": [1]})
        return {"n": 1}

    def refuse(ctx: JobContext) -> dict[str, Any]:
        ran.append(ctx.name)
        raise TrajectoryError("trajectory.amplitude_um: 9 µm beyond the range")

    reg.register("a", ok)
    reg.register("b", refuse)
    reg.register("c", ok)
    reg.sequence("abc", ("a", "b", "c"), "three steps")
    b, recs, events = fakes.FakeBridge(), fakes.RecorderFactory(), []
    state = StageState()
    out = run_job(reg, "abc", config=load_config(), bridge=b, state=state, recorder_factory=recs,
                  on_event=lambda k, m, f: events.append((k, m)))
    assert ran == ["a", "b"] and out.status == "failed" and out.error_type == "TrajectoryError"
    assert out.results == {"a": {"n": 1}}
    assert b.calls == ["arm", "disarm(armed=True)"] and not b.armed
    assert [r.name for r in recs.made] == ["a", "b"] and all(r.closed for r in recs.made)
    assert recs.made[1].events[-1][0] == "disarmed" and recs.made[0].events == []
    assert state.initialised is False and "b failed" in (state.stale_reason or "")
    assert ("job", "b failed") in events


def test_a_failing_sink_does_not_lose_the_outcome_and_summaries_serialise(fakes: ModuleType) -> None:
    reg = JobRegistry()
    reg.register("x", lambda ctx: {"v": 2}, needs_bridge=False)
    notes: list[str] = []
    out = run_job(reg, "x", config=load_config(), bridge=None, recorder_factory=lambda n, c, b: ClosingFails(),
                  on_event=lambda k, m, f: notes.append(m))
    assert out.status == "ok" and out.results == {"x": {"v": 2}}
    assert any("closing the recording failed: OSError: disk full" in n for n in notes)

    class Rec(fakes.FakeRecorder):
        def close(self) -> Any:
            super().close()
            return Summary("runs/x.mcap", 3)

    out = run_job(reg, "x", config=load_config(), bridge=None, recorder_factory=lambda n, c, b: Rec(n))
    assert out.as_dict()["recordings"] == [{"path": "runs/x.mcap", "samples": 3}]


def test_disarm_on_a_lost_link_is_reported_not_raised(fakes: ModuleType) -> None:
    class Lost(fakes.FakeBridge):
        def disarm(self) -> None:
            raise BridgeConnectionError("socket://127.0.0.1:5000: peer closed the connection")

    def job(ctx: JobContext) -> dict[str, Any]:
        raise BridgeConnectionError("socket://127.0.0.1:5000: peer closed the connection")

    reg = JobRegistry()
    reg.register("x", job)
    notes: list[str] = []
    out = run_job(reg, "x", config=load_config(), bridge=Lost(), on_event=lambda k, m, f: notes.append(m))
    assert out.status == "failed" and isinstance(out.exc, BridgeConnectionError)
    assert any(n.startswith("disarm failed: BridgeConnectionError") for n in notes)


def test_unknown_and_unwired_jobs_are_refused_before_anything_runs() -> None:
    reg = JobRegistry()
    reg.declare("track", "tracking")
    with pytest.raises(NotAvailable, match="'track' is not available in this build"):
        run_job(reg, "track", config=load_config(), bridge=None)
    with pytest.raises(UnknownJob, match="unknown job 'nope'"):
        run_job(reg, "nope", config=load_config(), bridge=None)


def test_a_stop_before_the_start_runs_nothing(fakes: ModuleType) -> None:
    import threading
    reg = JobRegistry()
    ran: list[int] = []
    reg.register("x", lambda ctx: ran.append(1) or {})
    stop = threading.Event()
    stop.set()
    out = run_job(reg, "x", config=load_config(), bridge=fakes.FakeBridge(), stop=stop)
    assert ran == [] and out.status == "stopped" and out.error_type == "JobStopped"
