#!/usr/bin/env python3
"""Print the service's overheads on this machine (timings are noisy on a shared machine).

  PYTHONPATH=. python scripts/bench_service.py [N]

- round trip of GET /v1/status over loopback HTTP (with the bearer token);
- start → outcome of an empty job (lease held), through the API;
- stop request → bridge disarmed, for a job that checks its stop event every 1 ms;
- delivery delay of a long-polled event.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import threading
import time
from typing import Any

from piezo_hil.jobs import JobContext, default_registry
from piezo_hil.service.client import ServiceClient
from piezo_hil.service.core import Service
from piezo_hil.service.runner import ServiceRunner


class TimedBridge:
    def __init__(self) -> None:
        self.disarmed_at: float | None = None

    def disarm(self) -> None:
        self.disarmed_at = time.perf_counter()

    def close(self) -> None:
        pass


def empty_job(ctx: JobContext) -> dict[str, Any]:
    return {}


def spin_job(ctx: JobContext) -> dict[str, Any]:
    while True:
        ctx.check_stop()
        time.sleep(0.001)


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def line(name: str, xs: list[float]) -> None:
    ms = [x * 1e3 for x in xs]
    print(f"{name:<34} median {statistics.median(ms):7.3f} ms   p90 {pct(ms, 0.9):7.3f} ms   "
          f"max {max(ms):7.3f} ms   (n={len(ms)})")


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 200
    bridge = TimedBridge()
    reg = default_registry()
    reg.register("init", empty_job)
    reg.register("track", spin_job)
    with tempfile.TemporaryDirectory() as d:
        svc = Service(registry=reg, bridge_factory=lambda u, c: bridge,
                      overrides={"service.state_dir": d, "service.port": 0})
        runner = ServiceRunner(svc).start()
        c = ServiceClient(runner.url, runner.token, client_name="bench")
        try:
            rt = []
            for _ in range(n):
                t0 = time.perf_counter()
                c.status()
                rt.append(time.perf_counter() - t0)
            line("GET /v1/status round trip", rt)
            c.acquire()
            jobs = []
            for _ in range(max(10, n // 10)):
                since = c.events(0)[1]
                t0 = time.perf_counter()
                jid = c.start("init")["job_id"]
                done = False
                while not done:
                    evs, since = c.events(since, timeout_s=2.0)
                    done = any(e["kind"] == "outcome" and e.get("job_id") == jid for e in evs)
                jobs.append(time.perf_counter() - t0)
            line("empty job: start → outcome", jobs)
            stops = []
            for _ in range(max(10, n // 20)):
                since = c.events(0)[1]
                jid = c.start("track")["job_id"]
                time.sleep(0.01)
                bridge.disarmed_at = None
                t0 = time.perf_counter()
                c.stop()
                while bridge.disarmed_at is None:
                    time.sleep(0.0002)
                stops.append(bridge.disarmed_at - t0)
                while svc.status()["job"] is not None:
                    time.sleep(0.001)
            line("stop request → disarm", stops)
            delays = []
            for _ in range(max(10, n // 10)):
                since = c.events(0)[1]
                stamp: list[float] = []

                def emit() -> None:
                    time.sleep(0.005)
                    stamp.append(time.perf_counter())
                    svc.events.add("bench", "tick")

                threading.Thread(target=emit).start()
                evs, _ = c.events(since, timeout_s=2.0)
                delays.append(time.perf_counter() - stamp[0])
            line("long-poll event delivery", delays)
            c.release()
        finally:
            runner.stop()


if __name__ == "__main__":
    main()
