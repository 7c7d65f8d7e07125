"""Start a ``python -m firmware_sim serve`` process for a test or a benchmark, and stop it for sure.

    with serve_pty(echo=True) as srv:          # srv.url == "serial:///dev/pts/N"
        t = open_serial(srv.url)
        ...
        srv.kill()                             # the device process dies: the host sees a lost link

    with serve_tcp(twin="p753_e501", seed=1, realtime=True) as srv:   # srv.url == "socket://127.0.0.1:PORT"
        ...

The server runs in its own process (as on a bench, where the bridge is another machine), its
stderr goes to a log file (``srv.log()`` reads it), and leaving the ``with`` block always ends
it: SIGTERM, then SIGKILL after a grace period. ``serve_in_thread`` runs a server loop in a thread
of this process instead, for tests that watch which device calls it makes.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ServerHandle", "ServerStartError", "read_exactly", "serve_in_thread", "serve_pty", "serve_tcp",
           "start_server"]

_REPO_ROOT = Path(__file__).resolve().parent.parent


class ServerStartError(RuntimeError):
    """The server process did not report its path/port in time (its log is in the message)."""


@dataclass
class ServerHandle:
    """A running server process: where to reach it, and how to end it."""

    proc: subprocess.Popen[str]
    ready_line: str
    url: str
    log_path: Path
    argv: list[str] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """End the process at once (SIGKILL), as a crash or a pulled cable would."""
        if self.alive():
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self, grace_s: float = 3.0) -> int:
        """End the process politely (SIGTERM), then by force after ``grace_s``; returns its exit code."""
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return int(self.proc.returncode)

    def log(self) -> str:
        """What the server wrote to stderr so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def wait_log(self, text: str, timeout_s: float = 5.0) -> bool:
        """Wait until ``text`` appears in the log (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log():
                return True
            time.sleep(0.01)
        return text in self.log()


def _server_argv(where: Sequence[str], *, echo: bool, echo_tick_s: float | None, twin: str | None,
                 seed: int | None, realtime: bool, paced_echo_hz: float | None = None,
                 rt_priority: int | None = None, extra: Sequence[str] = ()) -> list[str]:
    argv = [sys.executable, "-m", "firmware_sim", "serve", *where, *extra]
    if rt_priority is not None:
        argv += ["--rt-priority", str(rt_priority)]
    if paced_echo_hz is not None:
        argv += ["--paced-echo", repr(float(paced_echo_hz))]
    if echo:
        argv.append("--echo")
        if echo_tick_s is not None:
            argv += ["--echo-tick", repr(echo_tick_s)]
    if twin is not None:
        argv += ["--twin", twin]
    if seed is not None:
        argv += ["--seed", str(seed)]
    if realtime:
        argv.append("--realtime")
    return argv


def start_server(argv: list[str], to_url: Callable[[str], str], timeout_s: float = 20.0) -> ServerHandle:
    """Start ``argv`` and wait for its first stdout line; ``to_url(line)`` makes the URL."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("PYTHONUNBUFFERED", "1")
    fd, log_name = tempfile.mkstemp(prefix="firmware_sim-serve-", suffix=".log")
    log_path = Path(log_name)
    with os.fdopen(fd, "w") as log_file:
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=log_file,
            text=True, env=env, cwd=str(_REPO_ROOT), start_new_session=True,
        )
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    line = ""
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.05)
        if ready:
            line = proc.stdout.readline().strip()
            break
        if proc.poll() is not None:
            break
    if not line:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        text = log_path.read_text(errors="replace")
        raise ServerStartError(f"{' '.join(argv)} gave no path/port within {timeout_s:g} s; its log:\n{text}")
    return ServerHandle(proc=proc, ready_line=line, url=to_url(line), log_path=log_path, argv=argv)


@contextmanager
def _running(handle: ServerHandle) -> Iterator[ServerHandle]:
    try:
        yield handle
    finally:
        handle.stop()
        try:
            handle.log_path.unlink()
        except FileNotFoundError:
            pass


@contextmanager
def serve_pty(*, echo: bool = False, echo_tick_s: float | None = None, twin: str | None = None,
              seed: int | None = None, realtime: bool = False,
              paced_echo_hz: float | None = None, rt_priority: int | None = None,
              extra: Sequence[str] = ()) -> Iterator[ServerHandle]:
    """A pty server in its own process; ``handle.url`` is ``serial:///dev/pts/N``.

    ``extra``: more ``serve`` options, e.g. ``("--pin", "1", "--gc-off", "--spin-us", "200")``.
    """
    argv = _server_argv(["--pty"], echo=echo, echo_tick_s=echo_tick_s, twin=twin, seed=seed, realtime=realtime,
                        paced_echo_hz=paced_echo_hz, rt_priority=rt_priority, extra=extra)
    with _running(start_server(argv, lambda line: f"serial://{line}")) as handle:
        yield handle


@contextmanager
def serve_tcp(*, port: int = 0, echo: bool = False, echo_tick_s: float | None = None, twin: str | None = None,
              seed: int | None = None, realtime: bool = False,
              paced_echo_hz: float | None = None, rt_priority: int | None = None,
              extra: Sequence[str] = ()) -> Iterator[ServerHandle]:
    """A loopback TCP server in its own process; ``handle.url`` is ``socket://127.0.0.1:PORT``."""
    argv = _server_argv(["--tcp", str(port)], echo=echo, echo_tick_s=echo_tick_s, twin=twin, seed=seed,
                        realtime=realtime, paced_echo_hz=paced_echo_hz, rt_priority=rt_priority, extra=extra)
    with _running(start_server(argv, lambda line: f"socket://127.0.0.1:{int(line)}")) as handle:
        yield handle


@contextmanager
def serve_in_thread(serve: Callable[..., object], device: object, log: Callable[[str], None] | None = None,
                    **options: object) -> Iterator[str]:
    """Run ``serve(device, ...)`` (``firmware_sim.serve.serve_pty``/``serve_tcp``) in a thread of
    this process and yield its URL; leaving the block stops it and checks the thread ended.
    ``log`` gets the server's log lines (dropped by default); ``options`` go to ``serve``."""
    ready: list[str] = []
    stop = threading.Event()
    got = threading.Event()

    def on_ready(where: object) -> None:
        ready.append(f"serial://{where}" if isinstance(where, str) else f"socket://127.0.0.1:{where}")
        got.set()

    kwargs = {"on_ready": on_ready, "stop": stop.is_set, "log": log or (lambda _m: None), **options}
    th = threading.Thread(target=serve, args=(device,), kwargs=kwargs, daemon=True)
    th.start()
    if not got.wait(5.0):
        stop.set()
        raise ServerStartError(f"{getattr(serve, '__name__', serve)} did not report where it listens in 5 s")
    try:
        yield ready[0]
    finally:
        stop.set()
        th.join(5.0)
        assert not th.is_alive(), "the server thread did not stop"


def read_exactly(transport: object, n: int, timeout_s: float = 5.0) -> bytes:
    """Read from a host transport until ``n`` bytes arrived; AssertionError if not within ``timeout_s``."""
    got = bytearray()
    deadline = time.monotonic() + timeout_s
    while len(got) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"only {len(got)} of {n} bytes arrived in {timeout_s:g} s: {bytes(got)[:64]!r}")
        got += transport.read(min(left, 0.5))  # type: ignore[attr-defined]
    return bytes(got)
