"""The service's local HTTP/JSON API (stdlib ThreadingHTTPServer, 127.0.0.1 only, bearer token).

Every request needs ``Authorization: Bearer <token>`` (401 otherwise). Requests that drive
the stage also need ``X-Piezo-Lease: <lease id>`` (403 otherwise). See docs/service.md.
"""

from __future__ import annotations

import hmac
import json
import re
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable
from urllib.parse import parse_qs, urlsplit

from piezo_hil.errors import BridgeError, ConfigError, PiezoHilError
from piezo_hil.jobs import NotAvailable, UnknownJob
from piezo_hil.service.core import Service, ServiceError

MAX_BODY = 64 * 1024
LEASE_HEADER = "X-Piezo-Lease"
MAX_WAIT_S = 30.0
STREAM_PATH = "/v1/events/stream"
STREAM_PING_S = 0.5

Handler = Callable[["_Request"], tuple[int, Any]]


class _Request:
    def __init__(self, handler: "ApiHandler", match: re.Match[str], body: dict[str, Any], query: dict[str, str]):
        self.match, self.body, self.query = match, body, query
        self.lease = handler.headers.get(LEASE_HEADER)


def _float_q(q: dict[str, str], key: str, default: float, lo: float, hi: float) -> float:
    try:
        v = float(q.get(key, default))
    except ValueError:
        raise ConfigError(f"query parameter '{key}' must be a number, got {q.get(key)!r}") from None
    return min(hi, max(lo, v))


def _int_q(q: dict[str, str], key: str, default: int) -> int:
    try:
        return int(q.get(key, default))
    except ValueError:
        raise ConfigError(f"query parameter '{key}' must be an integer, got {q.get(key)!r}") from None


def _routes(svc: Service) -> list[tuple[str, re.Pattern[str], Handler]]:
    def body_dict(r: _Request, key: str) -> dict[str, Any]:
        v = r.body.get(key, {})
        if not isinstance(v, dict):
            raise ConfigError(f"request field '{key}' must be an object")
        return v

    return [
        ("GET", re.compile(r"/v1/status"), lambda r: (200, svc.status())),
        ("GET", re.compile(r"/v1/state"), lambda r: (200, svc.state())),
        ("GET", re.compile(r"/v1/jobs"), lambda r: (200, {"jobs": svc.jobs()})),
        ("GET", re.compile(STREAM_PATH), lambda r: (500, {})),   # served by ApiHandler._stream
        ("GET", re.compile(r"/v1/events"), lambda r: (200, dict(zip(("events", "last"), svc.events.since(
            _int_q(r.query, "since", 0), _float_q(r.query, "timeout", 0.0, 0.0, MAX_WAIT_S)))))),
        ("POST", re.compile(r"/v1/lease"), lambda r: (200, svc.acquire(str(r.body.get("client", ""))[:80]))),
        ("POST", re.compile(r"/v1/lease/renew"), lambda r: (200, svc.renew(r.lease))),
        ("DELETE", re.compile(r"/v1/lease"), lambda r: (200, svc.release(r.lease))),
        ("POST", re.compile(r"/v1/jobs/(?P<name>[a-z][a-z0-9_-]*)"),
         lambda r: (202, svc.start(r.lease, r.match["name"], body_dict(r, "overrides"), body_dict(r, "args")))),
        ("POST", re.compile(r"/v1/stop"), lambda r: (200, svc.stop(by=str(r.body.get("client", "a client"))[:80]))),
        ("POST", re.compile(r"/v1/live"), lambda r: (200, svc.live(r.lease, body_dict(r, "changes")))),
    ]


def _status_of(exc: PiezoHilError) -> int:
    if isinstance(exc, ServiceError):
        return exc.status
    if isinstance(exc, BridgeError):
        return 502      # the bridge behind the service failed (connection, protocol, fault…)
    if isinstance(exc, UnknownJob):
        return 404
    if isinstance(exc, NotAvailable):
        return 501
    if isinstance(exc, ConfigError):
        return 400
    return 500


class ApiHandler(BaseHTTPRequestHandler):
    server_version = "piezo-hil"
    sys_version = ""
    protocol_version = "HTTP/1.1"
    service: Service
    token: str
    routes: list[tuple[str, re.Pattern[str], Handler]]

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 — quiet; events carry what matters
        pass

    def _send(self, status: int, payload: Any, extra: dict[str, str] | None = None) -> None:
        data = json.dumps(payload, default=str).encode("utf-8")
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(data)

    def _error(self, status: int, message: str, kind: str, extra: dict[str, str] | None = None) -> None:
        self._send(status, {"error": message, "type": kind, "status": status}, extra)

    def _authorised(self) -> bool:
        got = self.headers.get("Authorization", "")
        scheme, _sep, token = got.partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(token.strip().encode(), self.token.encode())

    def _handle(self, method: str) -> None:
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            self.close_connection = True
            return self._error(400, "bad Content-Length", "BadRequest")
        if length > MAX_BODY:
            self.close_connection = True
            return self._error(413, f"request body over {MAX_BODY} bytes", "TooLarge")
        raw = self.rfile.read(length) if length > 0 else b""
        if not self._authorised():
            return self._error(401, "missing or wrong token: send 'Authorization: Bearer <token>' with the token "
                                    "from the service's token file", "Unauthorized",
                               {"WWW-Authenticate": 'Bearer realm="piezo-hil"'})
        url = urlsplit(self.path)
        allowed = [m for m, pat, _h in self.routes if pat.fullmatch(url.path)]
        route = next(((pat, h) for m, pat, h in self.routes if m == method and pat.fullmatch(url.path)), None)
        if route is None:
            if allowed:
                return self._error(405, f"{method} is not allowed on {url.path}; allowed: {', '.join(allowed)}",
                                   "MethodNotAllowed", {"Allow": ", ".join(allowed)})
            return self._error(404, f"no such endpoint: {method} {url.path} (see docs/service.md)", "NotFound")
        try:
            body: Any = json.loads(raw) if raw.strip() else {}
        except (ValueError, UnicodeDecodeError) as exc:
            return self._error(400, f"request body is not JSON: {exc}", "BadRequest")
        if not isinstance(body, dict):
            return self._error(400, "request body must be a JSON object", "BadRequest")
        query = {k: v[-1] for k, v in parse_qs(url.query).items()}
        if url.path == STREAM_PATH:
            return self._stream(query)
        pat, handler = route
        try:
            status, payload = handler(_Request(self, pat.fullmatch(url.path), body, query))  # type: ignore[arg-type]
        except PiezoHilError as exc:
            return self._error(_status_of(exc), " ".join(str(exc).split()), type(exc).__name__)
        except Exception as exc:  # noqa: BLE001 — never kill the server thread
            return self._error(500, f"internal error: {type(exc).__name__}: {exc}", "InternalError")
        self._send(status, payload)

    def _stream(self, query: dict[str, str]) -> None:
        """Server-sent events. With a lease header the stream also keeps the lease alive, and
        its breaking counts as the client's crash (the job is stopped, the stage disarmed)."""
        svc = self.service
        lease = self.headers.get(LEASE_HEADER)
        try:
            since = _int_q(query, "since", svc.events.last)
            if lease:
                svc.renew(lease)
        except PiezoHilError as exc:
            return self._error(_status_of(exc), " ".join(str(exc).split()), type(exc).__name__)
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        try:
            while not svc.closing:
                events, since = svc.events.since(since, timeout_s=STREAM_PING_S)
                chunks = [f"id: {e['seq']}\nevent: {e['kind']}\ndata: {json.dumps(e, default=str)}\n\n"
                          for e in events] or [": keep-alive\n\n"]
                self.wfile.write("".join(chunks).encode("utf-8"))
                self.wfile.flush()
                if lease:
                    svc.renew(lease)
        except OSError:
            if lease:
                svc.connection_dropped(lease)
        except PiezoHilError:
            pass  # the lease ended: so does its stream

    def do_GET(self) -> None:  # noqa: N802
        self._handle("GET")

    def do_POST(self) -> None:  # noqa: N802
        self._handle("POST")

    def do_DELETE(self) -> None:  # noqa: N802
        self._handle("DELETE")

    def do_PUT(self) -> None:  # noqa: N802
        self._handle("PUT")

    def do_PATCH(self) -> None:  # noqa: N802
        self._handle("PATCH")


class ApiServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True


def make_server(service: Service, token: str, port: int) -> ApiServer:
    """Bind the API on 127.0.0.1:`port` (0: any free port). Loopback only, by construction."""
    handler = type("BoundApiHandler", (ApiHandler,), {"service": service, "token": token,
                                                       "routes": _routes(service)})
    return ApiServer(("127.0.0.1", port), handler)
