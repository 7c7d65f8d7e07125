"""The controller service: one bridge, one driving client at a time, one job at a time.

Transport-free: the HTTP layer (``http.py``) maps requests onto these methods, and tests may
call them directly. All public methods are thread-safe.

Ownership is a *lease*: a client acquires it (refused with :class:`Busy` while another
client holds one), renews it, and releases it. Driving the stage (starting a job, live
changes) needs the lease; stopping does not — any authenticated client may stop the stage.
A lease that is not renewed within ``service.lease_s`` expires: its client is presumed dead,
its job is stopped and the stage disarmed.
"""

from __future__ import annotations

import collections
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from piezo_hil.config import Config, apply_live, config_to_dict, load_config, read_config_text, validate_live
from piezo_hil.errors import BridgeConnectionError, ConfigError, PiezoHilError
from piezo_hil.jobs import (JobOutcome, JobRegistry, LiveChannel, RecorderFactory, StageState, disarm_quietly,
                            run_job)
from piezo_hil.progress import ProgressState
from piezo_hil.service.state import StateStore, new_boot_id, utc_now


class ServiceError(PiezoHilError):
    """A request the service refuses; ``status`` is the HTTP status it maps to."""

    status = 400


class Busy(ServiceError):
    """Another client owns the stage, or a job is already running."""

    status = 409


class LeaseRequired(ServiceError):
    """The request drives the stage but carries no valid lease."""

    status = 403


class NothingRunning(ServiceError):
    status = 409


class ShuttingDown(ServiceError):
    status = 503


@dataclass
class Lease:
    id: str
    client: str
    expires_at: float
    acquired_at: str = field(default_factory=utc_now)


@dataclass
class Event:
    seq: int
    time: str
    kind: str
    message: str
    fields: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "time": self.time, "kind": self.kind, "message": self.message, **self.fields}


class EventLog:
    """A bounded, numbered event log with long-poll waiting."""

    def __init__(self, maxlen: int = 2000) -> None:
        self._events: collections.deque[Event] = collections.deque(maxlen=maxlen)
        self._seq = 0
        self._cond = threading.Condition()

    def add(self, kind: str, message: str, **fields: Any) -> int:
        with self._cond:
            self._seq += 1
            self._events.append(Event(self._seq, utc_now(), kind, message, fields))
            self._cond.notify_all()
            return self._seq

    def since(self, seq: int, timeout_s: float = 0.0) -> tuple[list[dict[str, Any]], int]:
        """Events after `seq`, waiting up to `timeout_s` for the first one; (events, last seq)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while self._seq <= seq:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            out = [e.as_dict() for e in self._events if e.seq > seq]
            return out, self._seq

    @property
    def last(self) -> int:
        with self._cond:
            return self._seq


@dataclass
class _Running:
    id: str
    name: str
    lease_id: str
    client: str
    config: Config
    base_config: Config
    stop: threading.Event
    live: LiveChannel
    progress: ProgressState
    thread: threading.Thread | None = None
    started_at: str = field(default_factory=utc_now)
    stop_reason: str | None = None


BridgeFactory = Callable[[str, Config], Any]


def _same(a: str, b: str) -> bool:
    """Constant-time comparison of ids that came from a client (any characters)."""
    return secrets.compare_digest(a.encode("utf-8", "replace"), b.encode("utf-8", "replace"))


class Service:
    """Owns one bridge (opened with `bridge_factory(config.bridge.url, config)`) and runs jobs."""

    def __init__(self, *, registry: JobRegistry, bridge_factory: BridgeFactory, config_path: str | None = None,
                 overrides: Mapping[str, Any] | None = None, recorder_factory: RecorderFactory | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._config_path = config_path
        self._config_text = read_config_text(config_path) if config_path is not None else None
        self._overrides = dict(overrides or {})
        self.config = load_config(config_path, self._overrides, text=self._config_text)
        self.registry = registry
        self._bridge_factory = bridge_factory
        self._recorder_factory = recorder_factory
        self._clock = clock
        self._lock = threading.RLock()
        self.boot_id = new_boot_id()
        self.started_at = utc_now()
        self.events = EventLog()
        self.store = StateStore(Path(self.config.service.state_dir), self.boot_id)
        loaded = self.store.load()
        self.stage: StageState = loaded.stage
        self.stale_at_boot = loaded.stale
        self.previous_boot_id = loaded.previous_boot_id
        self.last_outcome: dict[str, Any] | None = loaded.last_job
        self._lease: Lease | None = None
        self._job: _Running | None = None
        self._bridge: Any = None
        self._closing = False
        self._job_counter = 0
        self._last_keepalive = -1e18
        self.store.save(self.stage, self.last_outcome)
        if loaded.stale:
            self.events.add("state", self.stage.stale_reason or "state is stale", stale=True,
                            previous_boot_id=loaded.previous_boot_id)

    # -- bridge -------------------------------------------------------------------------------------
    def open_bridge(self) -> None:
        """Open the bridge now (the CLI does, to fail fast); jobs open it lazily otherwise."""
        with self._lock:
            self._ensure_bridge()

    def _ensure_bridge(self) -> Any:
        if self._bridge is None:
            self._bridge = self._bridge_factory(self.config.bridge.url, self.config)
            self.events.add("bridge", f"bridge opened: {self.config.bridge.url}", url=self.config.bridge.url)
        return self._bridge

    def _drop_bridge(self, why: str) -> None:
        b, self._bridge = self._bridge, None
        if b is not None:
            try:
                b.close()
            except Exception as exc:  # noqa: BLE001
                self.events.add("warning", f"closing the bridge failed: {exc}")
            self.events.add("bridge", f"bridge closed: {why}")

    # -- leases -------------------------------------------------------------------------------------
    def acquire(self, client: str) -> dict[str, Any]:
        with self._lock:
            self._expire_leases()
            if self._closing:
                raise ShuttingDown("the service is shutting down")
            if self._lease is not None:
                raise Busy(f"the stage is owned by client '{self._lease.client}' (lease since "
                           f"{self._lease.acquired_at}); try again when it is released")
            lease = Lease(secrets.token_hex(16), client or "anonymous", self._clock() + self.config.service.lease_s)
            self._lease = lease
            self.events.add("lease", f"client '{lease.client}' acquired the stage", client=lease.client)
            return {"lease": lease.id, "client": lease.client, "lease_s": self.config.service.lease_s}

    def _check_lease(self, lease_id: str | None) -> Lease:
        self._expire_leases()
        if not lease_id:
            raise LeaseRequired("this request drives the stage: acquire a lease first (POST /v1/lease) and send it "
                                "in the X-Piezo-Lease header")
        if self._lease is None or not _same(self._lease.id, lease_id):
            owner = f"; the stage is owned by '{self._lease.client}'" if self._lease else ""
            raise LeaseRequired(f"lease {lease_id[:8]}… is not valid (expired or released){owner}")
        return self._lease

    def renew(self, lease_id: str | None) -> dict[str, Any]:
        with self._lock:
            lease = self._check_lease(lease_id)
            lease.expires_at = self._clock() + self.config.service.lease_s
            return {"lease": lease.id, "lease_s": self.config.service.lease_s}

    def release(self, lease_id: str | None) -> dict[str, Any]:
        with self._lock:
            lease = self._check_lease(lease_id)
            self._lease = None
            self.events.add("lease", f"client '{lease.client}' released the stage", client=lease.client)
            job = self._job
            if job is not None and job.lease_id == lease.id:
                self._request_stop(job, f"client '{lease.client}' released the stage")
            return {"released": lease.id}

    def connection_dropped(self, lease_id: str) -> None:
        """The event stream of the lease holder broke: the client is gone, act as on expiry."""
        with self._lock:
            lease = self._lease
            if lease is not None and _same(lease.id, lease_id):
                self._end_lease(lease, f"connection of client '{lease.client}' dropped")

    def _expire_leases(self) -> None:
        lease = self._lease
        if lease is None or self._clock() < lease.expires_at:
            return
        self._end_lease(lease, f"lease of client '{lease.client}' expired")

    def _end_lease(self, lease: Lease, why: str) -> None:
        """The lease holder is presumed dead: stop its job, or disarm an idle stage."""
        self._lease = None
        self.events.add("lease", f"{why} (client gone?)", client=lease.client, expired=True)
        job = self._job
        if job is not None and job.lease_id == lease.id:
            self._request_stop(job, why)
        elif job is None and self._bridge is not None:
            ok = disarm_quietly(self._bridge, lambda m: self.events.add("warning", m))
            self.stage.invalidate(f"{why}; the stage was disarmed")
            self.events.add("disarmed", "stage disarmed at the safe output" if ok else "disarm failed",
                            reason=why)
            self._persist()

    @property
    def closing(self) -> bool:
        return self._closing

    def tick(self) -> None:
        """Periodic housekeeping: lease expiry, and the bridge's watchdog fed while idle and armed."""
        with self._lock:
            self._expire_leases()
            self._keepalive()

    def _keepalive(self) -> None:
        """A job that ends well may leave the stage armed, holding its last output, so that the
        next job starts from the state it left (the hysteresis memory stays valid). The firmware's
        watchdog would fault an idle armed bridge: between jobs the service feeds it with
        ``bridge.status()`` every quarter of ``bridge.watchdog_s``."""
        b = self._bridge
        if self._job is not None or b is None or getattr(b, "phase", None) not in ("armed",) \
                or not callable(getattr(b, "status", None)):
            return
        now = self._clock()
        if now - self._last_keepalive < self.config.bridge.watchdog_s / 4.0:
            return
        self._last_keepalive = now
        try:
            b.status()
        except PiezoHilError as exc:
            self.stage.invalidate(f"the bridge went safe while idle: {exc}")
            self.events.add("warning", f"bridge keep-alive failed: {exc}")
            disarm_quietly(b, lambda m: self.events.add("warning", m))
            if isinstance(exc, BridgeConnectionError):
                self._drop_bridge("link lost while idle")
            self._persist()

    # -- jobs ---------------------------------------------------------------------------------------
    def start(self, lease_id: str | None, name: str, overrides: Mapping[str, Any] | None = None,
              args: Mapping[str, Any] | None = None) -> dict[str, Any]:
        with self._lock:
            lease = self._check_lease(lease_id)
            if self._closing:
                raise ShuttingDown("the service is shutting down")
            if self._job is not None:
                raise Busy(f"job '{self._job.name}' ({self._job.id}) is running; stop it first")
            specs = self.registry.resolve(name)           # NotAvailable / UnknownJob
            cfg = load_config(self._config_path, {**self._overrides, **dict(overrides or {})},
                              override_source="job request", text=self._config_text)
            if cfg.bridge.url != self.config.bridge.url:
                raise ConfigError(f"config key 'bridge.url': this service owns {self.config.bridge.url}; "
                                  "a job cannot switch bridges")
            bridge = None
            if any(s.needs_bridge for s in specs):
                bridge = self._ensure_bridge()
            self._job_counter += 1
            job_id = f"{self.boot_id[:8]}-{self._job_counter}"
            job = _Running(job_id, name, lease.id, lease.client, cfg, cfg, threading.Event(), LiveChannel(),
                           ProgressState(lambda snap, jid=job_id: self._progress_event(jid, snap)))
            job.thread = threading.Thread(target=self._run, args=(job, bridge, dict(args or {})),
                                          name=f"job-{name}", daemon=True)
            self._job = job
            self.events.add("job", f"job '{name}' ({job_id}) started by '{lease.client}'", job_id=job_id, job=name,
                            client=lease.client)
            job.thread.start()
            return {"job_id": job_id, "job": name, "config": config_to_dict(cfg)}

    def _progress_event(self, job_id: str, snap: dict[str, Any]) -> None:
        fields = {k: v for k, v in snap.items() if k != "message"}
        self.events.add("progress", str(snap["phase"]), job_id=job_id, note=snap.get("message", ""), **fields)

    def _run(self, job: _Running, bridge: Any, args: dict[str, Any]) -> None:
        outcome: JobOutcome
        try:
            outcome = run_job(self.registry, job.name, config=job.config, bridge=bridge, progress=job.progress,
                              stop=job.stop, state=self.stage, live=job.live, args=args,
                              recorder_factory=self._recorder_factory,
                              on_event=lambda k, m, f: self.events.add(k, m, job_id=job.id, **f))
        except Exception as exc:  # noqa: BLE001 — resolve() passed in start(); anything here is a bug
            outcome = JobOutcome(job.name, "failed", error=f"{type(exc).__name__}: {exc}",
                                 error_type=type(exc).__name__)
        result = outcome.as_dict()
        result.update(job_id=job.id, client=job.client, started_at=job.started_at, ended_at=utc_now(),
                      stop_reason=job.stop_reason)
        with self._lock:
            if isinstance(outcome.exc, BridgeConnectionError):
                self._drop_bridge(f"link lost during {job.name}")
            self.last_outcome = result
            self._job = None
            self._persist()
            self.events.add("outcome", f"job '{job.name}' ({job.id}) {outcome.status}"
                            + (f": {outcome.error}" if outcome.error else ""), **result)

    def _request_stop(self, job: _Running, reason: str) -> None:
        if not job.stop.is_set():
            job.stop_reason = reason
            job.stop.set()
            self.events.add("stop", f"stopping job '{job.name}' ({job.id}): {reason}", job_id=job.id, reason=reason)

    def stop(self, by: str = "a client", wait_s: float = 0.0) -> dict[str, Any]:
        """Ask the running job to stop (it disarms the stage); optionally wait for it to end."""
        with self._lock:
            job = self._job
            if job is None:
                return {"stopped": None, "message": "no job is running"}
            self._request_stop(job, f"stop requested by {by}")
        if wait_s > 0 and job.thread is not None:
            job.thread.join(wait_s)
        return {"stopped": job.id, "job": job.name, "ended": not (job.thread and job.thread.is_alive())}

    def live(self, lease_id: str | None, changes: Mapping[str, Any]) -> dict[str, Any]:
        with self._lock:
            lease = self._check_lease(lease_id)
            job = self._job
            if job is None or job.lease_id != lease.id:
                raise NothingRunning("no job of yours is running: live changes apply to a running job")
            spec = self.registry.spec(job.name)
            steps = [self.registry.spec(s) for s in spec.steps] if spec.steps else [spec]
            if not any(s.live for s in steps):
                raise ConfigError(f"job '{job.name}' does not accept live changes")
            ok = validate_live(job.config, changes, reference=job.base_config)
            job.config = apply_live(job.config, ok)
            version = job.live.push(ok)
            self.events.add("live", f"live change by '{lease.client}': "
                            + ", ".join(f"{k}={v}" for k, v in ok.items()), job_id=job.id, changes=ok,
                            version=version)
            return {"applied": ok, "version": version}

    # -- status -------------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        with self._lock:
            self._expire_leases()
            job = self._job
            lease = self._lease
            return {
                "service": {"boot_id": self.boot_id, "started_at": self.started_at, "closing": self._closing},
                "bridge": {"url": self.config.bridge.url, "open": self._bridge is not None},
                "owner": None if lease is None else {"client": lease.client, "since": lease.acquired_at,
                                                     "expires_in_s": round(lease.expires_at - self._clock(), 3)},
                "job": None if job is None else {"job_id": job.id, "job": job.name, "client": job.client,
                                                 "started_at": job.started_at, "stopping": job.stop.is_set(),
                                                 "progress": job.progress.snapshot()},
                "state": self.state(),
                "last_outcome": self.last_outcome,
                "events": self.events.last,
            }

    def state(self) -> dict[str, Any]:
        with self._lock:
            return {**self.stage.as_dict(), "stale_at_boot": self.stale_at_boot,
                    "previous_boot_id": self.previous_boot_id, "boot_id": self.boot_id,
                    "file": str(self.store.path)}

    def jobs(self) -> list[dict[str, Any]]:
        return self.registry.describe()

    def _persist(self) -> None:
        try:
            self.store.save(self.stage, self.last_outcome)
        except OSError as exc:
            self.events.add("warning", f"could not write the state file: {exc}")

    # -- shutdown -----------------------------------------------------------------------------------
    def shutdown(self, reason: str = "service shutting down") -> None:
        """Stop the job, wait for it (service.stop_timeout_s), disarm, close the bridge, persist."""
        with self._lock:
            if self._closing:
                return
            self._closing = True
            job = self._job
            if job is not None:
                self._request_stop(job, reason)
        if job is not None and job.thread is not None:
            job.thread.join(self.config.service.stop_timeout_s)
            if job.thread.is_alive():
                self.events.add("warning", f"job '{job.name}' did not stop within "
                                f"{self.config.service.stop_timeout_s:g} s; disarming anyway")
        with self._lock:
            if self._bridge is not None:
                ok = disarm_quietly(self._bridge, lambda m: self.events.add("warning", m))
                self.events.add("disarmed", "stage disarmed at the safe output" if ok else "disarm failed",
                                reason=reason)
                self.stage.invalidate(f"{reason}: the stage was disarmed")
            self._drop_bridge(reason)
            self._lease = None
            self._persist()
            self.events.add("service", f"service stopped: {reason}")
