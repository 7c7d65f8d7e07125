"""The byte pipe every bridge backend sits on (docs/architecture.md, "Transport").

A transport moves bytes and knows nothing of messages: framing lives in
``piezo_hil.protocol``. Three calls make the whole contract:

* ``write(data)`` sends one whole frame per call, in one system call where the
  medium allows it (so no Nagle split on TCP, one bulk transfer on USB);
* ``read(timeout_s)`` returns what has arrived, waiting at most ``timeout_s``
  seconds for the first byte; ``b""`` means nothing came in time;
* ``close()`` releases the port; it is idempotent.

A lost link (device process gone, socket disconnected, USB device unplugged)
raises :class:`~piezo_hil.errors.BridgeConnectionError` whose message says
which link and what happened; a write the device does not take in time raises
:class:`~piezo_hil.errors.BridgeTimeoutError`.
"""

from __future__ import annotations

import errno as _errno
from typing import Protocol, runtime_checkable

from piezo_hil.errors import BridgeConnectionError, BridgeTimeoutError

__all__ = [
    "Transport",
    "TransportBase",
    "BridgeConnectionError",
    "BridgeTimeoutError",
    "describe_os_error",
    "BRIDGE_URL_OPTIONS",
    "strip_bridge_options",
]


@runtime_checkable
class Transport(Protocol):
    """A host-side byte pipe to a bridge (see module docstring)."""

    def write(self, data: bytes) -> None: ...

    def read(self, timeout_s: float) -> bytes: ...

    def close(self) -> None: ...


class TransportBase:
    """Shared bookkeeping for concrete transports: a name, the closed flag, byte counters.

    Subclasses implement ``_write``, ``_read`` and ``_close``; this class turns a call on
    a closed transport into a clear :class:`BridgeConnectionError` and counts traffic.
    """

    #: short scheme name used in messages ("serial", "socket", "usb", ...)
    kind: str = "transport"

    def __init__(self, url: str) -> None:
        self.url = url
        self.closed = False
        self.bytes_written = 0
        self.bytes_read = 0

    # --- the contract ---------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Send ``data`` (one whole frame) to the device."""
        self._check_open("write")
        if not data:
            return
        self._write(bytes(data))
        self.bytes_written += len(data)

    def read(self, timeout_s: float) -> bytes:
        """Return the bytes that have arrived, waiting at most ``timeout_s`` s; ``b""`` on timeout."""
        self._check_open("read")
        if timeout_s < 0:
            timeout_s = 0.0
        data = self._read(timeout_s)
        self.bytes_read += len(data)
        return data

    def close(self) -> None:
        """Release the link. Safe to call more than once, and after the link was lost."""
        if self.closed:
            return
        self.closed = True
        self._close()

    def __enter__(self) -> TransportBase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return f"<{type(self).__name__} {self.url} {state}>"

    # --- for subclasses -------------------------------------------------------
    def _write(self, data: bytes) -> None:
        raise NotImplementedError

    def _read(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def _check_open(self, what: str) -> None:
        if self.closed:
            raise BridgeConnectionError(f"{self.kind} link {self.url}: {what} after close()")

    def _lost(self, what: str, detail: str) -> BridgeConnectionError:
        """Build the error for a lost link; marks the transport closed (the caller raises it)."""
        try:
            self.close()
        except Exception:  # noqa: BLE001 - the link is already gone; closing is best effort
            pass
        return BridgeConnectionError(f"{self.kind} link {self.url} lost on {what}: {detail}")


#: URL query keys read by the Bridge layer above the transport (e.g. ``?timeout=1.0``, the reply
#: timeout in s); transports accept them in their URLs and leave them alone.
BRIDGE_URL_OPTIONS = frozenset({"timeout"})


def strip_bridge_options(url: str) -> str:
    """``socket://h:1?timeout=2&logging=debug`` -> ``socket://h:1?logging=debug`` (see BRIDGE_URL_OPTIONS)."""
    base, sep, query = url.partition("?")
    if not sep:
        return url
    kept = [kv for kv in query.split("&") if kv and kv.split("=", 1)[0] not in BRIDGE_URL_OPTIONS]
    return f"{base}?{'&'.join(kept)}" if kept else base


def describe_os_error(exc: OSError) -> str:
    """Say in words what an OS error on a link means for a bench user."""
    code = exc.errno
    if code == _errno.EIO:
        return f"device process gone or port hung up (EIO: {exc.strerror})"
    if code in (_errno.ENODEV, _errno.ENXIO):
        return f"device removed ({_errno.errorcode.get(code, code)}: {exc.strerror})"
    if code in (_errno.ECONNRESET, _errno.EPIPE, _errno.ECONNABORTED):
        return f"socket disconnected by the peer ({_errno.errorcode.get(code, code)})"
    if code == _errno.EBADF:
        return "port already closed (EBADF)"
    name = _errno.errorcode.get(code, str(code)) if code is not None else "?"
    return f"{name}: {exc.strerror or exc}"
