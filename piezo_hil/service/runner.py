"""Running the service: token and discovery files, the HTTP thread, housekeeping, signals."""

from __future__ import annotations

import json
import os
import secrets
import signal
import sys
import threading
from typing import Any, Mapping, TextIO

from piezo_hil.config import Config
from piezo_hil.jobs import JobRegistry, RecorderFactory
from piezo_hil.service.core import BridgeFactory, Service
from piezo_hil.service.http import ApiServer, make_server
from piezo_hil.service.state import SERVICE_FILE, TOKEN_FILE, utc_now, write_private


class ServiceRunner:
    """A Service behind its HTTP API, with a token file and a service.json for clients.

    ``start()`` returns once the API listens; ``stop(reason)`` shuts everything down cleanly
    (job stopped, stage disarmed, bridge closed, files removed).
    """

    def __init__(self, service: Service, port: int | None = None, tick_s: float | None = None) -> None:
        self.service = service
        self.token = secrets.token_urlsafe(32)
        self._port = service.config.service.port if port is None else port
        # housekeeping often enough to feed the bridge watchdog (every quarter of it) and see leases expire
        self._tick_s = tick_s if tick_s is not None else min(0.05, service.config.bridge.watchdog_s / 8.0)
        self._server: ApiServer | None = None
        self._threads: list[threading.Thread] = []
        self._halt = threading.Event()
        self.stopped = threading.Event()
        sd = service.store.dir
        self.token_path = sd / TOKEN_FILE
        self.service_path = sd / SERVICE_FILE

    @property
    def url(self) -> str:
        assert self._server is not None, "start() first"
        return f"http://127.0.0.1:{self._server.server_address[1]}"

    def start(self) -> "ServiceRunner":
        self._server = make_server(self.service, self.token, self._port)
        write_private(self.token_path, self.token + "\n")
        write_private(self.service_path, json.dumps({
            "url": self.url, "pid": os.getpid(), "boot_id": self.service.boot_id, "started_at": utc_now(),
            "token_file": str(self.token_path)}, indent=2) + "\n")
        t = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.1},
                             name="piezo-hil-api", daemon=True)
        h = threading.Thread(target=self._housekeeping, name="piezo-hil-leases", daemon=True)
        self._threads = [t, h]
        for th in self._threads:
            th.start()
        self.service.events.add("service", f"service listening on {self.url}", url=self.url,
                                boot_id=self.service.boot_id)
        return self

    def _housekeeping(self) -> None:
        while not self._halt.wait(self._tick_s):
            self.service.tick()

    def stop(self, reason: str = "service shutting down") -> None:
        if self.stopped.is_set():
            return
        self._halt.set()
        self.service.shutdown(reason)
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
        for p in (self.token_path, self.service_path):
            try:
                p.unlink()
            except FileNotFoundError:
                pass
        self.stopped.set()


def serve_forever(config: Config, *, config_path: str | None, overrides: Mapping[str, Any],
                  bridge_factory: BridgeFactory, registry: JobRegistry, recorder_factory: RecorderFactory | None,
                  err: TextIO | None = None) -> int:
    """`piezo-hil serve`: run until SIGTERM or SIGINT, then shut down cleanly; returns the exit code."""
    err = err if err is not None else sys.stderr
    service = Service(registry=registry, bridge_factory=bridge_factory, config_path=config_path,
                      overrides=overrides, recorder_factory=recorder_factory)
    if service.stale_at_boot:
        print(f"piezo-hil: note: {service.stage.stale_reason}", file=err)
    service.open_bridge()            # fail fast (exit 3) when the bridge is not there
    runner = ServiceRunner(service)
    try:
        runner.start()
    except OSError as exc:
        service.shutdown(f"cannot listen: {exc}")
        from piezo_hil.errors import ConfigError
        raise ConfigError(f"service.port {config.service.port}: cannot listen on 127.0.0.1 ({exc.strerror})") \
            from None
    print(f"piezo-hil: serving {service.config.bridge.url} on {runner.url} "
          f"(token in {runner.token_path}, boot {service.boot_id[:8]})", file=err, flush=True)
    received: list[int] = []
    done = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        received.append(signum)
        done.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        while not done.wait(0.5):
            pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        name = signal.Signals(received[0]).name if received else "exit"
        runner.stop(f"service shutting down ({name})")
        print(f"piezo-hil: service stopped ({name}); stage disarmed, state saved in {service.store.path}",
              file=err, flush=True)
    return 0


__all__ = ["ServiceRunner", "serve_forever"]
