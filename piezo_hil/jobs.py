"""Jobs: the procedures the CLI and the service run, looked up by name.

A job is a plain function ``job(ctx: JobContext) -> dict`` (its result, JSON-able). Everything
it may touch comes in the context: the validated configuration, the bridge (already open,
not yet configured), a progress reporter, a recorder, a stop event, the stage state kept
between jobs, a channel of live gain/trajectory changes, and the subcommand's own arguments.

Wiring a procedure is one line in :func:`default_registry`::

    reg.register("init", piezo_hil.procedures.init.init_job)

A name that is declared but not registered is "not available in this build": the CLI exits
with code 2 and the service answers 501, instead of pretending.

:func:`run_job` runs a job (or a sequence such as ``run`` = init → identify → track) with the
guarantees the service and the CLI both rely on: a recorder per step, always closed; on a stop,
a failure or an interruption the bridge is disarmed (safe output) *before* the recording is
closed, and the stage state is marked unknown.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import threading
import traceback
from dataclasses import asdict, dataclass, field, is_dataclass
from typing import Any, Callable, Iterator, Mapping, Protocol

from piezo_hil.config import Config
from piezo_hil.errors import LifecycleError, PiezoHilError
from piezo_hil.progress import NullProgress, Progress
from piezo_hil.telemetry import NullRecorder


class JobStopped(PiezoHilError):
    """Raised inside a job (by :meth:`JobContext.check_stop`) when a stop was requested."""


class NotAvailable(PiezoHilError):
    """The job is declared but its procedure is not wired into this build."""


class UnknownJob(PiezoHilError):
    """No job of that name exists."""


# --- what jobs see ---------------------------------------------------------------------------
class Recorder(Protocol):
    """The subset of the telemetry recorder (``publisher.begin_run(...)``) the runner uses."""

    def event(self, kind: str, message: str, **fields: Any) -> None: ...
    def close(self) -> Any: ...


class BridgeLike(Protocol):
    """What the runner and the service call on a bridge: the safe paths only (docs/service.md)."""

    def disarm(self) -> None: ...
    def close(self) -> None: ...


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


@dataclass
class StageState:
    """What is known about the stage between jobs.

    ``initialised``: the full-loop initialisation ran and nothing has disturbed the stage since.
    ``hysteresis_memory``: the reversal points (or whatever the model needs) at the end of the
    last job; only meaningful while ``initialised``. ``model``: the identified hysteresis model.
    ``controller_state``: the adapted controller estimates (θ̂ etc.) for a warm start.
    ``stale_reason``: why the initialisation was lost, when it was.
    """

    initialised: bool = False
    initialised_at: str | None = None
    hysteresis_memory: dict[str, Any] | None = None
    model: dict[str, Any] | None = None
    controller_state: dict[str, Any] | None = None
    stale_reason: str | None = None

    def mark_initialised(self, hysteresis_memory: dict[str, Any] | None = None) -> None:
        self.initialised = True
        self.initialised_at = _now()
        self.hysteresis_memory = hysteresis_memory
        self.stale_reason = None

    def invalidate(self, reason: str) -> None:
        """The stage may have moved in an unknown way: initialisation must be redone."""
        self.initialised = False
        self.hysteresis_memory = None
        self.stale_reason = reason

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "StageState":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


class LiveChannel:
    """Validated live changes (dotted keys → values) from the service to a running job.

    The job calls :meth:`poll` in its loop (say every few hundred ticks, never per tick if it
    can help it) and applies what it gets to its controller/trajectory.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: dict[str, Any] = {}
        self.version = 0

    def push(self, changes: Mapping[str, Any]) -> int:
        with self._lock:
            self._pending.update(changes)
            self.version += 1
            return self.version

    def poll(self) -> dict[str, Any]:
        """Changes since the last poll (empty dict: none)."""
        with self._lock:
            out, self._pending = self._pending, {}
            return out


@dataclass
class JobContext:
    name: str
    config: Config
    bridge: Any | None
    progress: Progress = field(default_factory=NullProgress)
    rec: Any = field(default_factory=NullRecorder)
    stop: threading.Event = field(default_factory=threading.Event)
    state: StageState = field(default_factory=StageState)
    live: LiveChannel = field(default_factory=LiveChannel)
    args: dict[str, Any] = field(default_factory=dict)

    @property
    def stopped(self) -> bool:
        return self.stop.is_set()

    def check_stop(self) -> None:
        """Raise JobStopped if a stop was requested; call it in every loop of a job."""
        if self.stop.is_set():
            raise JobStopped(f"{self.name}: stopped on request")


JobFunc = Callable[[JobContext], Mapping[str, Any] | None]
RecorderFactory = Callable[[str, Config, Any], Any]


@dataclass
class JobSpec:
    name: str
    summary: str
    func: JobFunc | None = None
    needs_bridge: bool = True
    records: bool = True
    live: bool = False
    steps: tuple[str, ...] = ()

    @property
    def available(self) -> bool:
        return self.func is not None


class JobRegistry:
    """Names → job specs. Declared names without a function are 'not available in this build'."""

    def __init__(self) -> None:
        self._specs: dict[str, JobSpec] = {}

    def declare(self, name: str, summary: str, *, needs_bridge: bool = True, records: bool = True,
                live: bool = False) -> None:
        self._specs[name] = JobSpec(name, summary, None, needs_bridge, records, live)

    def register(self, name: str, func: JobFunc, *, summary: str | None = None,
                 needs_bridge: bool | None = None, records: bool | None = None, live: bool | None = None) -> None:
        old = self._specs.get(name)
        self._specs[name] = JobSpec(
            name, summary if summary is not None else (old.summary if old else name), func,
            needs_bridge if needs_bridge is not None else (old.needs_bridge if old else True),
            records if records is not None else (old.records if old else True),
            live if live is not None else (old.live if old else False))

    def sequence(self, name: str, steps: tuple[str, ...], summary: str) -> None:
        """A job made of other jobs run in turn on the same bridge and state (e.g. run)."""
        self._specs[name] = JobSpec(name, summary, None, True, True, False, steps)

    def spec(self, name: str) -> JobSpec:
        if name not in self._specs:
            raise UnknownJob(f"unknown job '{name}'; known: {', '.join(self._specs)}")
        return self._specs[name]

    def resolve(self, name: str) -> list[JobSpec]:
        """The specs to run for `name` (a sequence expands); NotAvailable if any is not wired."""
        spec = self.spec(name)
        specs = [self.spec(s) for s in spec.steps] if spec.steps else [spec]
        missing = [s.name for s in specs if not s.available]
        if missing:
            what = f"'{name}'" if missing == [name] else f"'{name}' (needs {', '.join(missing)})"
            raise NotAvailable(f"job {what} is not available in this build")
        return specs

    def names(self) -> list[str]:
        return list(self._specs)

    def describe(self) -> list[dict[str, Any]]:
        out = []
        for s in self._specs.values():
            try:
                self.resolve(s.name)
                ok = True
            except NotAvailable:
                ok = False
            out.append({"name": s.name, "summary": s.summary, "available": ok,
                        "needs_bridge": s.needs_bridge, "live": s.live, "steps": list(s.steps)})
        return out


KNOWN_JOBS: tuple[tuple[str, str, bool, bool, bool], ...] = (
    # name, summary, needs_bridge, records, accepts live changes
    ("init", "full-loop initialisation: ramp 0 → top → bottom, hold (§2.2.3)", True, True, False),
    ("identify", "major loop and hysteresis-model fit (§2.4)", True, True, False),
    ("validate", "check the identified model on minor loops (§2.5)", True, True, False),
    ("feedforward", "open-loop tracking with the inverse model (§2.6)", True, True, False),
    ("track", "closed-loop tracking of the configured trajectory (ch. 3–4)", True, True, True),
    ("bench", "the benchmark suite: every controller on the thesis's trajectories (on the twin)", False, False,
     False),
    ("report", "tables and figures from recorded runs", False, False, False),
    ("replay", "replay a recorded run into Rerun", False, False, False),
    ("twin-serve", "serve the emulated bridge on a pty or TCP port", False, False, False),
    ("twin-inspect", "print the twin's parameters and a quick characterisation", False, False, False),
)


def declared_registry() -> JobRegistry:
    """Every job the CLI knows, declared, none wired (tests wire their own)."""
    reg = JobRegistry()
    for name, summary, bridge, records, live in KNOWN_JOBS:
        reg.declare(name, summary, needs_bridge=bridge, records=records, live=live)
    reg.sequence("run", ("init", "identify", "track"), "the main job: initialise, identify, track")
    return reg


def default_registry() -> JobRegistry:
    """Every job the CLI knows, with the procedures of piezo_hil.procedures.jobs wired in."""
    reg = declared_registry()
    from piezo_hil.procedures.jobs import register_all
    register_all(reg)
    return reg


def default_recorder_factory(name: str, config: Config, bridge: Any) -> Any:
    """The recorder of one job step: the telemetry publisher with an MCAP sink (one file per step
    under ``recording.mcap_dir``) and, for tracking, the Rerun sink of ``recording.rerun``
    (spawn a viewer, connect to ``rerun_target``, or save to the ``rerun_target`` .rrd)."""
    import functools
    from pathlib import Path

    from piezo_hil.config import config_to_dict, servo_rate_hz
    from piezo_hil.telemetry import Publisher
    r = config.recording
    sinks: list[Any] = []
    if r.mcap:
        from piezo_hil.telemetry.mcap_sink import McapSink
        Path(r.mcap_dir).mkdir(parents=True, exist_ok=True)
        sinks.append(functools.partial(McapSink, r.mcap_dir))
    if name == "track" and r.rerun != "off":
        from piezo_hil.telemetry.rerun_sink import RerunSink
        kw: dict[str, Any] = ({"save": r.rerun_target} if r.rerun == "save" else
                              {"connect_url": r.rerun_target or "rerun+http://127.0.0.1:9876/proxy"}
                              if r.rerun == "connect" else {"spawn": True})
        sinks.append(functools.partial(RerunSink, **kw))
    if not sinks:
        return NullRecorder()
    terms: tuple[str, ...] = ()
    thetas: tuple[str, ...] = ()
    rate: float | None = None
    if name == "track":
        from piezo_hil.procedures.build import controller_names
        terms, thetas = controller_names(config)
        rate = servo_rate_hz(config)
    info = None
    if bridge is not None and getattr(bridge, "info", None) is not None:
        as_dict = getattr(bridge.info, "as_dict", None)
        info = as_dict() if callable(as_dict) else None
    publisher = Publisher(sinks, process=r.sinks_in == "process")
    try:
        rec = publisher.begin_run(name, config=config_to_dict(config), bridge_info=info,
                                  term_names=terms, theta_names=thetas, sample_rate_hz=rate)
    except BaseException:
        publisher.close()
        raise
    return _OwnedRecorder(rec, publisher)


class _OwnedRecorder:
    """A run's recorder that also stops its publisher's sink host when the run closes. The hot
    methods are the recorder's own bound methods (no extra call per sample)."""

    def __init__(self, rec: Any, publisher: Any) -> None:
        self._rec, self._publisher = rec, publisher
        self._closed = False
        self.sample, self.block, self.event = rec.sample, rec.block, rec.event

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rec, name)

    def close(self, *args: Any, **kwargs: Any) -> Any:
        self._closed = True
        try:
            return self._rec.close(*args, **kwargs)
        finally:
            self._publisher.close()

    def __enter__(self) -> _OwnedRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        if not self._closed:
            self.close()


# --- running ---------------------------------------------------------------------------------
@dataclass
class JobOutcome:
    """How a job ended. status: "ok", "stopped" or "failed"."""

    name: str
    status: str
    results: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    error_type: str | None = None
    recordings: list[Any] = field(default_factory=list)
    exc: BaseException | None = field(default=None, repr=False)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("exc")
        d["recordings"] = [asdict(r) if is_dataclass(r) and not isinstance(r, type) else
                           r if isinstance(r, (str, int, float, dict, list, type(None))) else str(r)
                           for r in self.recordings]
        return d


@contextlib.contextmanager
def keepalive(bridge: Any, watchdog_s: float, *, raise_errors: bool = True) -> Iterator[None]:
    """Feed the bridge's watchdog (``status()`` every quarter of it) while the host does something
    long with the stage held armed (a fit, closing a recording), as the service does between jobs.
    A failed feed is raised afterwards (the stage went safe) unless ``raise_errors`` is false."""
    if bridge is None or getattr(bridge, "phase", None) != "armed":
        yield
        return
    done = threading.Event()
    errors: list[BaseException] = []

    def feed() -> None:
        while not done.wait(watchdog_s / 4.0):
            try:
                bridge.status()
            except Exception as exc:  # noqa: BLE001 - reported after the computation
                errors.append(exc)
                return

    th = threading.Thread(target=feed, name="piezo-hil keep-alive", daemon=True)
    th.start()
    try:
        yield
    finally:
        done.set()
        th.join()
    if errors and raise_errors:
        raise errors[0]


def disarm_quietly(bridge: Any, note: Callable[[str], None] = lambda _m: None) -> bool:
    """Disarm to the safe output. LifecycleError (already disarmed) counts as done.

    Returns False when the bridge could not be reached (its firmware watchdog goes safe anyway).
    """
    if bridge is None:
        return True
    try:
        bridge.disarm()
        return True
    except LifecycleError:
        return True
    except Exception as exc:  # noqa: BLE001 — the stage must be made safe whatever else failed
        note(f"disarm failed: {type(exc).__name__}: {exc}")
        return False


def run_job(registry: JobRegistry, name: str, *, config: Config, bridge: Any | None,
            progress: Progress | None = None, stop: threading.Event | None = None,
            state: StageState | None = None, live: LiveChannel | None = None,
            args: Mapping[str, Any] | None = None, recorder_factory: RecorderFactory | None = None,
            on_event: Callable[[str, str, dict[str, Any]], None] | None = None) -> JobOutcome:
    """Run job `name` (a sequence runs its steps in turn) and report how it ended.

    Never raises for errors inside the job: they come back in the outcome (``exc`` keeps the
    exception for the caller's exit code). NotAvailable/UnknownJob are raised before anything
    runs. KeyboardInterrupt (Ctrl-C) is treated as a stop; its outcome has
    error_type "Interrupted".
    """
    specs = registry.resolve(name)
    stop = stop if stop is not None else threading.Event()
    state = state if state is not None else StageState()
    live = live if live is not None else LiveChannel()
    progress = progress if progress is not None else NullProgress()
    emit = on_event or (lambda _k, _m, _f: None)
    outcome = JobOutcome(name, "ok")
    rec: Any = NullRecorder()
    uses_bridge = any(s.needs_bridge for s in specs)
    for i, spec in enumerate(specs):
        with keepalive(bridge, config.bridge.watchdog_s, raise_errors=False):   # the held stage between steps
            rec = recorder_factory(spec.name, config, bridge) if (recorder_factory and spec.records) else NullRecorder()
        ctx = JobContext(spec.name, config, bridge if spec.needs_bridge else None, progress, rec, stop,
                         state, live, dict(args or {}))
        last = i == len(specs) - 1
        try:
            if stop.is_set():
                raise JobStopped(f"{spec.name}: stopped before it started")
            emit("job", f"{spec.name} started", {"job": spec.name, "phase": "start"})
            result = spec.func(ctx) if spec.func else None  # resolve() guarantees func
            outcome.results[spec.name] = dict(result or {})
            if stop.is_set():  # the job returned early because of the stop
                raise JobStopped(f"{spec.name}: stopped on request")
        except JobStopped as exc:
            outcome.status, outcome.error, outcome.error_type, outcome.exc = "stopped", str(exc), "JobStopped", exc
        except KeyboardInterrupt as exc:
            stop.set()
            kind = "Interrupted" if type(exc) is KeyboardInterrupt else type(exc).__name__
            outcome.status, outcome.error, outcome.error_type = "stopped", f"{spec.name}: {kind.lower()}", kind
            outcome.exc = exc
        except Exception as exc:  # noqa: BLE001 — reported in the outcome, cleanup below
            outcome.status, outcome.error, outcome.error_type, outcome.exc = "failed", str(exc) or repr(exc), \
                type(exc).__name__, exc
            if not isinstance(exc, PiezoHilError):
                outcome.error = f"{type(exc).__name__}: {exc} (a bug: {traceback.format_exc(limit=-1).strip()})"
        finally:
            if outcome.status != "ok" and uses_bridge:
                # safe output first, then the recording is closed with the disarm in it
                ok = disarm_quietly(bridge, lambda m: emit("warning", m, {"job": spec.name}))
                state.invalidate(f"{spec.name} {outcome.status}: {outcome.error}")
                try:
                    rec.event("disarmed", "stage disarmed at the safe output" if ok else "disarm failed",
                              reason=outcome.status)
                except Exception:  # noqa: BLE001
                    pass
            with keepalive(bridge if outcome.status == "ok" else None, config.bridge.watchdog_s, raise_errors=False):
                summary = _close(rec, lambda m: emit("warning", m, {"job": spec.name}))
            if summary is not None:
                outcome.recordings.append(summary)
            progress.finish()
        emit("job", f"{spec.name} {outcome.status}", {"job": spec.name, "phase": "end", "status": outcome.status})
        if outcome.status != "ok" or last:
            break
    return outcome


def _close(rec: Any, note: Callable[[str], None]) -> Any:
    try:
        return rec.close()
    except Exception as exc:  # noqa: BLE001 — never lose the outcome because a sink failed
        note(f"closing the recording failed: {type(exc).__name__}: {exc}")
        return None
