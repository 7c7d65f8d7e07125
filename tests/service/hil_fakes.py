"""Small real fakes for the CLI and service tests: a bridge with a first-order plant, a recorder
that remembers what it was given, and jobs that really drive them (not stubs).

Loaded by the `fakes` fixture of tests/conftest.py and the subprocess script
serve_fake.py.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any

from piezo_hil.errors import BridgeConnectionError, DataError, FaultError, LifecycleError
from piezo_hil.jobs import JobContext, JobRegistry, declared_registry


class FakeBridge:
    """open → arm → servo_step… → disarm → close, with u clamped to the stage limits (as the firmware
    does) and a first-order plant y' = (g·u - y)/τ (τ = 2.36 ms, §3.2.2; g = 1.2 µm/V). With
    `watchdog_s` > 0, an armed bridge without a frame (servo_step, status) for that long faults
    and goes to the safe output, like the firmware."""

    def __init__(self, url: str = "fake://", safe_v: float = 0.0, log: Path | None = None,
                 dt_s: float = 1e-4, watchdog_s: float = 0.0) -> None:
        self.url, self.safe_v, self.log, self.dt_s = url, safe_v, log, dt_s
        self.calls: list[str] = []
        self.armed = False
        self.closed = False
        self.u_v = safe_v
        self.y_um = 1.2 * safe_v
        self.lock = threading.Lock()
        self.watchdog_s = watchdog_s
        self.clock = time.monotonic
        self.last_frame = self.clock()
        self.status_calls = 0

    def _note(self, what: str) -> None:
        self.calls.append(what)
        if self.log is not None:
            with self.log.open("a") as f:
                f.write(json.dumps({"bridge": what, "t": time.time()}) + "\n")

    @property
    def phase(self) -> str:
        return "closed" if self.closed else "armed" if self.armed else "configured"

    def status(self) -> dict[str, Any]:
        """Feeds the watchdog, like the HAL's status()."""
        self._watchdog()
        self.status_calls += 1
        return {"armed": self.armed}

    def _watchdog(self) -> None:
        now = self.clock()
        if self.armed and self.watchdog_s and now - self.last_frame > self.watchdog_s:
            self.armed, self.u_v = False, self.safe_v
            self._note("fault WATCHDOG")
            raise FaultError(f"bridge fault WATCHDOG: no frame for {now - self.last_frame:.3f} s", 3, "WATCHDOG")
        self.last_frame = now

    def arm(self) -> None:
        if self.closed:
            raise BridgeConnectionError("bridge closed")
        self.armed = True
        self._note("arm")

    def servo_step(self, u_v: float) -> float:
        with self.lock:
            if not self.armed:
                raise LifecycleError("servo_step before arm")
            self._watchdog()
            self.u_v = min(10.0, max(-2.0, u_v))
            self.y_um += self.dt_s / 2.36e-3 * (1.2 * self.u_v - self.y_um)
            return self.y_um

    def disarm(self) -> None:
        with self.lock:
            self._note(f"disarm(armed={self.armed})")
            if not self.armed:
                raise LifecycleError("disarm: not armed")
            self.armed = False
            self.u_v = self.safe_v

    def close(self) -> None:
        self.closed = True
        self._note("close")


class FakeRecorder:
    """Keeps samples and events; an event after close is a test failure (ordering check)."""

    def __init__(self, name: str, log: Path | None = None) -> None:
        self.name, self.log = name, log
        self.samples = 0
        self.events: list[tuple[str, str, dict[str, Any]]] = []
        self.closed = False

    def sample(self, t_s: float, u_v: float, y_um: float, *rest: Any, **kw: Any) -> None:
        assert not self.closed, "sample after close"
        self.samples += 1

    def event(self, kind: str, message: str, **fields: Any) -> None:
        assert not self.closed, f"event {kind!r} after close"
        self.events.append((kind, message, fields))
        if self.log is not None:
            with self.log.open("a") as f:
                f.write(json.dumps({"rec_event": kind, "job": self.name}) + "\n")

    def close(self) -> dict[str, Any]:
        assert not self.closed, "closed twice"
        self.closed = True
        if self.log is not None:
            with self.log.open("a") as f:
                f.write(json.dumps({"rec_close": self.name, "samples": self.samples}) + "\n")
        return {"path": f"mem://{self.name}", "samples": self.samples}


class RecorderFactory:
    def __init__(self, log: Path | None = None) -> None:
        self.made: list[FakeRecorder] = []
        self.log = log

    def __call__(self, name: str, config: Any, bridge: Any) -> FakeRecorder:
        r = FakeRecorder(name, self.log)
        self.made.append(r)
        return r


# --- jobs that really drive the fake bridge -------------------------------------------------------
def init_job(ctx: JobContext) -> dict[str, Any]:
    """Ramp 0 → top → bottom in `steps` steps, hold; mark the stage initialised."""
    b, c = ctx.bridge, ctx.config.init
    steps = int(ctx.args.get("steps", 200))
    pause = float(ctx.args.get("step_s", 0.0))
    b.arm()
    ctx.progress.phase("initialise", total=steps)
    y = 0.0
    for i in range(steps):
        ctx.check_stop()
        x = i / (steps - 1)
        u = c.top_v * 2 * x if x < 0.5 else c.top_v - (c.top_v - c.bottom_v) * (2 * x - 1)
        y = b.servo_step(u)
        ctx.rec.sample(i * b.dt_s, u, y)
        ctx.progress.update(i + 1)
        if pause:
            time.sleep(pause)
    ctx.state.mark_initialised({"reversals_v": [c.top_v, c.bottom_v]})
    return {"steps": steps, "final_um": round(y, 6)}


def identify_job(ctx: JobContext) -> dict[str, Any]:
    """Least-squares gain y/u over a slow major loop; needs initialisation."""
    if not ctx.state.initialised:
        raise DataError("identify needs an initialised stage: run init first")
    b = ctx.bridge
    us, ys = [], []
    ctx.progress.phase("major loop", total=400)
    for i in range(400):
        ctx.check_stop()
        x = i / 399
        u = -2.0 + 18.0 * x if x < 0.5 else 7.0 - 18.0 * (x - 0.5)   # the major loop -2 → 7 → -2 V
        for _ in range(30):
            y = b.servo_step(u)
        us.append(u)
        ys.append(y)
        ctx.progress.update(i + 1)
    n = len(us)
    mu, my = sum(us) / n, sum(ys) / n
    gain = sum((u - mu) * (y - my) for u, y in zip(us, ys)) / sum((u - mu) ** 2 for u in us)
    ctx.state.model = {"gain_um_per_v": gain}
    return {"gain_um_per_v": round(gain, 4)}


def track_job(ctx: JobContext) -> dict[str, Any]:
    """Integral control of the fake plant on the configured sine; applies live gain changes."""
    b, t = ctx.bridge, ctx.config.trajectory
    gain = (ctx.state.model or {}).get("gain_um_per_v", 1.2)
    k = ctx.config.controller.k or 7000.0
    ki = k / 7000.0 * 300.0 / gain
    steps = int(ctx.args.get("steps", 2000))
    pause = float(ctx.args.get("step_s", 0.0))
    if not b.armed:
        b.arm()
    u, integral, err2, applied = 0.0, 0.0, 0.0, []
    y = b.servo_step(u)
    ctx.progress.phase("track", total=steps)
    for i in range(steps):
        ctx.check_stop()
        if i % 10 == 0:
            live = ctx.live.poll()
            if "controller.k" in live:
                k = live["controller.k"]
                ki = k / 7000.0 * 300.0 / gain
                applied.append(k)
                ctx.rec.event("config", f"k = {k}", k=k)
        ts = i * b.dt_s
        yd = t.offset_um + t.amplitude_um * (1 - math.cos(2 * math.pi * t.frequency_hz * ts))
        e = yd - y
        err2 += e * e
        integral += ki * e * b.dt_s
        u = yd / gain + integral              # feedforward from the identified gain + integral action
        y = b.servo_step(u)
        ctx.rec.sample(ts, u, y)
        ctx.progress.update(i + 1)
        if pause:
            time.sleep(pause)
    return {"rms_um": math.sqrt(err2 / steps), "k_applied": applied, "final_k": k}


def fault_job(ctx: JobContext) -> dict[str, Any]:
    ctx.bridge.arm()
    raise FaultError("bridge fault WATCHDOG: no host command for 0.1 s; output at the safe value", 3, "WATCHDOG")


def registry(with_track: bool = True) -> JobRegistry:
    reg = declared_registry()
    reg.register("init", init_job)
    reg.register("identify", identify_job)
    if with_track:
        reg.register("track", track_job, live=True)
    reg.register("bench", fault_job, needs_bridge=True)
    return reg
