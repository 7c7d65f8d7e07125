"""A client of the service's HTTP API (stdlib urllib), used by `piezo-hil --service URL …`."""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import socket
import threading
import urllib.error
import urllib.request
from pathlib import Path
from urllib.parse import urlsplit
from typing import Any, Iterator, Mapping

from piezo_hil import errors
from piezo_hil.errors import ConfigError, PiezoHilError
from piezo_hil.jobs import NotAvailable, UnknownJob
from piezo_hil.progress import Progress
from piezo_hil.service.http import LEASE_HEADER
from piezo_hil.service.state import SERVICE_FILE, TOKEN_FILE


class ServiceConnectionError(PiezoHilError):
    """The service cannot be reached (not running, wrong URL) or the connection dropped."""


class ServiceProtocolError(PiezoHilError):
    """The service answered something that is not its API (or timed out)."""


class ServiceRefused(PiezoHilError):
    """The service refused the request: bad token (401), no lease (403), busy (409)."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def read_token(token_file: str | None, state_dir: str) -> str:
    """The token: --token-file, else $PIEZO_HIL_TOKEN, else <state_dir>/token."""
    if token_file is None and os.environ.get("PIEZO_HIL_TOKEN"):
        return os.environ["PIEZO_HIL_TOKEN"].strip()
    path = Path(token_file) if token_file else Path(state_dir) / TOKEN_FILE
    try:
        return path.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise ConfigError(f"cannot read the service token from {path} ({exc.strerror or exc}); "
                          "give --token-file or set PIEZO_HIL_TOKEN") from None


def discover_url(state_dir: str) -> str:
    """The URL of the service whose service.json is in `state_dir` (for --service auto)."""
    path = Path(state_dir) / SERVICE_FILE
    try:
        return str(json.loads(path.read_text(encoding="utf-8"))["url"])
    except FileNotFoundError:
        raise ServiceConnectionError(f"no service is running with state directory {state_dir} "
                                     f"({path} not found): start `piezo-hil serve`") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ServiceProtocolError(f"{path} is unreadable: {exc}") from None


class ServiceClient:
    def __init__(self, url: str, token: str, *, client_name: str = "piezo-hil", timeout_s: float = 10.0) -> None:
        if not url.startswith("http://"):
            raise ConfigError(f"--service {url!r}: expected http://127.0.0.1:PORT")
        self.url = url.rstrip("/")
        self.token = token
        self.client_name = client_name
        self.timeout_s = timeout_s
        self.lease: str | None = None

    # -- transport --
    def request(self, method: str, path: str, body: Mapping[str, Any] | None = None,
                timeout_s: float | None = None) -> Any:
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {self.token}")
        req.add_header("Content-Type", "application/json")
        if self.lease:
            req.add_header(LEASE_HEADER, self.lease)
        try:
            with urllib.request.urlopen(req, timeout=timeout_s or self.timeout_s) as resp:
                return json.loads(resp.read() or b"null")
        except urllib.error.HTTPError as exc:
            try:
                payload = json.loads(exc.read() or b"{}")
                msg, kind = payload.get("error", exc.reason), payload.get("type", "")
            except ValueError:
                msg, kind = str(exc.reason), ""
            if exc.code == 400:
                raise ConfigError(f"service refused: {msg}") from None
            if exc.code == 502:  # the bridge behind the service: keep the error's family (exit code)
                cls = getattr(errors, str(kind), None)
                if isinstance(cls, type) and issubclass(cls, errors.BridgeError) and cls is not errors.FaultError:
                    raise cls(f"service: {msg}") from None
                if cls is errors.FaultError:
                    raise errors.FaultError(f"service: {msg}") from None
            if exc.code == 404 and kind == "UnknownJob":
                raise UnknownJob(msg) from None
            if exc.code == 501:
                raise NotAvailable(f"service: {msg}") from None
            raise ServiceRefused(f"service refused ({exc.code}): {msg}", exc.code) from None
        except (urllib.error.URLError, ConnectionError, socket.timeout, TimeoutError) as exc:
            reason = getattr(exc, "reason", exc)
            if isinstance(reason, (socket.timeout, TimeoutError)):
                raise ServiceProtocolError(f"service at {self.url} did not answer in time") from None
            raise ServiceConnectionError(f"cannot reach the service at {self.url}: {reason}") from None
        except ValueError as exc:
            raise ServiceProtocolError(f"service at {self.url} sent something that is not JSON: {exc}") from None

    # -- API --
    def status(self) -> dict[str, Any]:
        return self.request("GET", "/v1/status")

    def state(self) -> dict[str, Any]:
        return self.request("GET", "/v1/state")

    def jobs(self) -> dict[str, Any]:
        return self.request("GET", "/v1/jobs")

    def acquire(self) -> dict[str, Any]:
        r = self.request("POST", "/v1/lease", {"client": self.client_name})
        self.lease = r["lease"]
        return r

    def renew(self) -> dict[str, Any]:
        return self.request("POST", "/v1/lease/renew", {})

    def release(self) -> None:
        if self.lease:
            try:
                self.request("DELETE", "/v1/lease")
            finally:
                self.lease = None

    @contextlib.contextmanager
    def leased(self, renew_every_s: float | None = None) -> Iterator["ServiceClient"]:
        """Hold the lease for the block (renewed in the background), release it afterwards."""
        info = self.acquire()
        halt = threading.Event()
        period = renew_every_s or max(0.05, float(info.get("lease_s", 10.0)) / 3.0)

        def renew() -> None:
            while not halt.wait(period):
                try:
                    self.renew()
                except PiezoHilError:
                    return

        t = threading.Thread(target=renew, daemon=True)
        t.start()
        try:
            yield self
        finally:
            halt.set()
            t.join(1.0)
            with contextlib.suppress(PiezoHilError):
                self.release()

    def start(self, job: str, overrides: Mapping[str, Any] | None = None,
              args: Mapping[str, Any] | None = None) -> dict[str, Any]:
        return self.request("POST", f"/v1/jobs/{job}", {"overrides": dict(overrides or {}),
                                                        "args": dict(args or {})})

    def stop(self) -> dict[str, Any]:
        return self.request("POST", "/v1/stop", {"client": self.client_name})

    def live(self, changes: Mapping[str, Any]) -> dict[str, Any]:
        return self.request("POST", "/v1/live", {"changes": dict(changes)})

    def events(self, since: int = 0, timeout_s: float = 0.0) -> tuple[list[dict[str, Any]], int]:
        r = self.request("GET", f"/v1/events?since={since}&timeout={timeout_s}",
                         timeout_s=timeout_s + self.timeout_s)
        return r["events"], r["last"]


class EventStream:
    """The service's server-sent events (GET /v1/events/stream). Opened with the lease, the
    stream keeps the lease alive, and if this process dies the service notices at once."""

    def __init__(self, client: "ServiceClient", since: int, timeout_s: float = 10.0) -> None:
        u = urlsplit(client.url)
        self._conn = http.client.HTTPConnection(u.hostname or "127.0.0.1", u.port or 80, timeout=timeout_s)
        headers = {"Authorization": f"Bearer {client.token}"}
        if client.lease:
            headers[LEASE_HEADER] = client.lease
        try:
            self._conn.request("GET", f"/v1/events/stream?since={since}", headers=headers)
            self._resp = self._conn.getresponse()
        except (OSError, http.client.HTTPException) as exc:
            raise ServiceConnectionError(f"cannot reach the service at {client.url}: {exc}") from None
        if self._resp.status != 200:
            try:
                msg = json.loads(self._resp.read() or b"{}").get("error", self._resp.reason)
            except ValueError:
                msg = self._resp.reason
            raise ServiceRefused(f"service refused ({self._resp.status}): {msg}", self._resp.status)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        data: list[str] = []
        while True:
            try:
                raw = self._resp.readline()
            except (OSError, http.client.HTTPException) as exc:
                if isinstance(exc, (socket.timeout, TimeoutError)):
                    raise ServiceProtocolError("the service's event stream went silent") from None
                raise ServiceConnectionError(f"the service's event stream broke: {exc}") from None
            if not raw:
                raise ServiceConnectionError("the service closed its event stream (shutting down?)")
            line = raw.decode("utf-8").rstrip("\r\n")
            if line.startswith("data:"):
                data.append(line[5:].strip())
            elif not line and data:
                try:
                    yield json.loads("\n".join(data))
                except ValueError as exc:
                    raise ServiceProtocolError(f"bad event from the service: {exc}") from None
                data = []

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._resp.close()
        with contextlib.suppress(Exception):
            self._conn.close()


def _outcome(e: Mapping[str, Any]) -> dict[str, Any]:
    return {k: e.get(k) for k in ("name", "status", "results", "error", "error_type", "recordings", "job_id",
                                  "stop_reason")}


def follow_job(client: ServiceClient, job: str, overrides: Mapping[str, Any], args: Mapping[str, Any],
               progress: Progress) -> dict[str, Any]:
    """Lease the stage, start `job`, show its progress, and return its outcome.

    The lease is held through the event stream: if this process is killed, the service stops
    the job and disarms at once. Ctrl-C asks the service to stop and waits for the outcome.
    The lease is released *before* the stream is closed, so a normal end is not a crash.
    """
    client.acquire()
    stream: EventStream | None = None
    try:
        stream = EventStream(client, client.events(0)[1])
        job_id = client.start(job, overrides, args)["job_id"]
        phase = None
        interrupted = False
        events = iter(stream)
        while True:
            try:
                e = next(events)
            except KeyboardInterrupt:
                if interrupted:
                    raise
                interrupted = True
                client.stop()
                continue
            if e.get("job_id") != job_id:
                continue
            if e["kind"] == "progress":
                if e.get("phase") != phase:
                    phase = e.get("phase")
                    progress.phase(str(phase), e.get("total"))
                progress.update(float(e.get("done") or 0.0), str(e.get("note") or ""))
            elif e["kind"] == "outcome":
                progress.finish()
                out = _outcome(e)
                if interrupted:
                    out["error_type"] = "Interrupted"
                return out
    finally:
        with contextlib.suppress(PiezoHilError):
            client.release()
        if stream is not None:
            stream.close()
