"""Serial-port and TCP transports over pyserial's ``serial_for_url``.

URLs this module opens:

* ``serial:///dev/ttyACM0`` (and ``serial:///dev/pts/7``, ``serial://COM3``) -- a native port;
  pyserial options go in the query: ``serial:///dev/ttyUSB0?baudrate=921600``;
* a plain device path, ``/dev/ttyACM0``;
* any pyserial URL: ``socket://127.0.0.1:PORT`` (TCP, with TCP_NODELAY set here, because
  pyserial leaves Nagle's algorithm on), ``loop://``, ``rfc2217://host:port``, ``spy://...``.

``spin_us=N`` in the query (native ports and ``socket://``): each read first polls for up to
N µs without sleeping, so a reply that follows within that time costs no wake-up (lockstep servo
on a core of its own); the default 0 sleeps in ``poll()`` at once.

Reads wait on the port's file descriptor with ``select`` (no busy wait); a native port
or a socket is read with one system call that takes whatever has arrived.
"""

from __future__ import annotations

import errno
import functools
import os
import select
import socket
import time
from collections.abc import Callable
from urllib.parse import parse_qsl, urlsplit

import serial  # pyserial

from piezo_hil.errors import BridgeConnectionError, BridgeTimeoutError, ConfigError
from piezo_hil.hal.transports.base import TransportBase, describe_os_error, strip_bridge_options

__all__ = ["open_serial", "SerialTransport", "SocketTransport", "PySerialTransport"]

_READ_CHUNK = 65536
_DEFAULT_BAUD = 115200  # USB CDC-ACM ignores it; a real UART bridge board would use the query
_WRITE_TIMEOUT_S = 2.0
_SERIAL_OPTIONS = {"baudrate": int, "rtscts": bool, "dsrdtr": bool, "xonxoff": bool, "exclusive": bool}


def _parse_bool(key: str, value: str) -> bool:
    low = value.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"serial URL option {key}={value!r}: expected 1/0, true/false, yes/no")


def _split_native(url: str) -> tuple[str, dict[str, object]]:
    """``serial:///dev/ttyACM0?baudrate=9600`` -> ("/dev/ttyACM0", {"baudrate": 9600})."""
    rest = url[len("serial://"):] if url.startswith("serial://") else url
    path, _, query = rest.partition("?")
    if not path:
        raise ConfigError(f"serial URL {url!r} names no port (expected serial:///dev/ttyACM0)")
    opts: dict[str, object] = {}
    for key, value in parse_qsl(query, keep_blank_values=True):
        kind = _SERIAL_OPTIONS.get(key)
        if kind is None:
            allowed = ", ".join(sorted(_SERIAL_OPTIONS))
            raise ConfigError(f"serial URL {url!r}: unknown option {key!r} (allowed: {allowed})")
        if kind is bool:
            opts[key] = _parse_bool(key, value)
        else:
            try:
                opts[key] = int(value)
            except ValueError:
                raise ConfigError(f"serial URL {url!r}: option {key}={value!r} is not an integer") from None
    return path, opts


def open_serial(url: str, *, write_timeout_s: float = _WRITE_TIMEOUT_S) -> TransportBase:
    """Open a pyserial link by URL (see module docstring) and return its transport.

    Raises :class:`BridgeConnectionError` when the port cannot be opened, naming the
    port and the usual cause (missing device, permission: the ``dialout`` group, refused TCP).
    Query keys of the Bridge layer (``timeout``) are accepted and ignored here.
    """
    url = strip_bridge_options(url)
    url, spin_s = _take_spin(url)
    if url.startswith("socket://"):
        t = _open_socket(url, write_timeout_s)
        t.spin_s = spin_s
        return t
    scheme = urlsplit(url).scheme if "://" in url else ""
    if scheme in ("", "serial"):
        path, opts = _split_native(url)
        opts.setdefault("baudrate", _DEFAULT_BAUD)
        opts.setdefault("exclusive", True)
        try:
            port = serial.serial_for_url(path, timeout=0, write_timeout=write_timeout_s, **opts)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise BridgeConnectionError(_open_hint(url, exc)) from exc
        if hasattr(port, "fileno"):
            try:
                port.fileno()
                st = SerialTransport(url, port, write_timeout_s)
                st.spin_s = spin_s
                return st
            except (AttributeError, NotImplementedError, serial.SerialException):
                pass
        if spin_s:
            port.close()
            raise ConfigError(f"{url}: spin_us needs a port with a file descriptor (a tty, a pty or socket://)")
        return PySerialTransport(url, port)
    if spin_s:
        raise ConfigError(f"{url}: spin_us applies to native ports and socket:// only")
    # any other pyserial URL handler (loop://, rfc2217://, spy://, alt://, ...)
    try:
        port = serial.serial_for_url(url, timeout=0, write_timeout=write_timeout_s)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise BridgeConnectionError(_open_hint(url, exc)) from exc
    return PySerialTransport(url, port)


def _take_spin(url: str) -> tuple[str, float]:
    """Remove ``spin_us=N`` from the URL's query; returns (url without it, N µs as seconds).

    ``spin_us``: after each write the transport polls for the reply without sleeping for up to
    N µs before it waits in ``poll()``; a lockstep round trip shorter than that costs no wake-up.
    """
    base, sep, query = url.partition("?")
    if not sep:
        return url, 0.0
    kept, spin = [], 0.0
    for kv in query.split("&"):
        key, _, value = kv.partition("=")
        if key == "spin_us":
            try:
                spin = float(value)
            except ValueError:
                raise ConfigError(f"{url}: spin_us={value!r} is not a number") from None
            if not 0.0 <= spin <= 100_000.0:
                raise ConfigError(f"{url}: spin_us={value} outside 0..100000 µs")
        elif kv:
            kept.append(kv)
    return (f"{base}?{'&'.join(kept)}" if kept else base), spin * 1e-6


def _open_hint(url: str, exc: BaseException) -> str:
    text = str(exc)
    hint = ""
    err = getattr(exc, "errno", None)
    if err == errno.ENOENT or "No such file" in text:
        hint = " (no such port: is the board plugged in, or the firmware_sim server running?)"
    elif err == errno.EACCES or "Permission denied" in text:
        hint = " (permission denied: add the user to the 'dialout' group, see docs/usb-and-serial-setup.md)"
    elif "Connection refused" in text:
        hint = " (connection refused: nothing listens on that port; start `python -m firmware_sim serve --tcp PORT`)"
    elif "lock" in text.lower() or "busy" in text.lower():
        hint = " (the port is held by another process)"
    return f"cannot open {url}: {text}{hint}"


def _open_socket(url: str, write_timeout_s: float) -> SocketTransport:
    try:
        port = serial.serial_for_url(url, timeout=0, write_timeout=write_timeout_s)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise BridgeConnectionError(_open_hint(url, exc)) from exc
    sock = getattr(port, "_socket", None)
    if not isinstance(sock, socket.socket):
        port.close()
        raise BridgeConnectionError(f"cannot open {url}: pyserial gave no socket object")
    return SocketTransport(url, port, sock, write_timeout_s)


def _wait_writable(fd: int | socket.socket, timeout_s: float) -> None:
    select.select([], [fd], [], timeout_s)


def _write_all(send: Callable[[memoryview], int], wait: Callable[[float], object], data: bytes, timeout_s: float,
               lost: Callable[[str, str], Exception], who: str) -> None:
    """Write all of ``data`` with the non-blocking ``send``: one call in the usual case (a frame
    fits the tty or socket buffer), else ``wait(left)`` for room, for at most ``timeout_s``."""
    view = memoryview(data)
    deadline = 0.0
    while True:
        try:
            n = send(view)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            raise lost("write", describe_os_error(exc)) from exc
        view = view[n:]
        if not view:
            return
        if not deadline:
            deadline = time.monotonic() + timeout_s
        left = deadline - time.monotonic()
        if left <= 0:
            raise BridgeTimeoutError(f"{who} took no data for {timeout_s:g} s ({len(view)} of {len(data)} bytes unsent)")
        wait(left)


class SerialTransport(TransportBase):
    """A native port (a tty or a pty) read and written through its file descriptor."""

    kind = "serial"
    spin_s = 0.0   # s to poll without sleeping before each blocking read (URL option spin_us)

    def __init__(self, url: str, port: serial.SerialBase, write_timeout_s: float) -> None:
        super().__init__(url)
        self._port = port
        self._fd: int = port.fileno()
        self._write_timeout_s = write_timeout_s
        self._send = functools.partial(os.write, self._fd)
        self._wait_writable = functools.partial(_wait_writable, self._fd)
        self._who = f"serial link {url}: the device"   # names the link in a write timeout
        self._poll = select.poll()
        self._poll.register(self._fd, select.POLLIN | select.POLLPRI)

    def _write(self, data: bytes) -> None:
        _write_all(self._send, self._wait_writable, data, self._write_timeout_s, self._lost, self._who)

    def _read(self, timeout_s: float) -> bytes:
        if self.spin_s > 0.0 and timeout_s > 0.0:
            fd, clock = self._fd, time.monotonic
            end = clock() + min(self.spin_s, timeout_s)
            while True:
                try:
                    data = os.read(fd, _READ_CHUNK)
                except BlockingIOError:
                    data = b""
                except OSError as exc:
                    raise self._lost("read", describe_os_error(exc)) from exc
                if data:
                    return data
                # a raw tty with VMIN=0 answers "nothing yet" with 0 bytes, not EAGAIN: a hang-up
                # is told apart below, by poll() reporting the port readable with nothing to read
                if clock() >= end:
                    break
            timeout_s = max(0.0, timeout_s - self.spin_s)
        try:
            events = self._poll.poll(timeout_s * 1000.0)
        except InterruptedError:
            return b""
        if not events:
            return b""
        try:
            data = os.read(self._fd, _READ_CHUNK)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise self._lost("read", describe_os_error(exc)) from exc
        if not data:
            # readable with nothing to read: the other end of the tty hung up
            raise self._lost("read", "port hung up (end of file): device process gone or cable unplugged")
        return data

    def _close(self) -> None:
        try:
            self._port.close()
        except (serial.SerialException, OSError):
            pass


class SocketTransport(TransportBase):
    """``socket://host:port``: pyserial opens the TCP connection, we read and write the socket."""

    kind = "socket"
    spin_s = 0.0   # as SerialTransport.spin_s

    def __init__(self, url: str, port: serial.SerialBase, sock: socket.socket, write_timeout_s: float) -> None:
        super().__init__(url)
        self._port = port
        self._sock = sock
        # pyserial leaves Nagle on: a frame written after a small one would wait ~40 ms.
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # non-blocking: one send/recv system call each; a socket with a timeout would poll
        # before every call, and we poll ourselves (reads) or only when the buffer is full (writes)
        sock.setblocking(False)
        self._write_timeout_s = write_timeout_s
        self._wait_writable = functools.partial(_wait_writable, sock)
        self._who = f"socket link {url}: the server"
        self._poll = select.poll()
        self._poll.register(sock.fileno(), select.POLLIN | select.POLLPRI)

    def _write(self, data: bytes) -> None:
        _write_all(self._sock.send, self._wait_writable, data, self._write_timeout_s, self._lost, self._who)

    def _read(self, timeout_s: float) -> bytes:
        if self.spin_s > 0.0 and timeout_s > 0.0:
            recv, clock = self._sock.recv, time.monotonic
            end = clock() + min(self.spin_s, timeout_s)
            while True:
                try:
                    data = recv(_READ_CHUNK)
                except BlockingIOError:
                    if clock() < end:
                        continue
                    break
                except OSError as exc:
                    raise self._lost("read", describe_os_error(exc)) from exc
                if not data:
                    raise self._lost("read", "socket disconnected (the server closed the connection or exited)")
                return data
            timeout_s = max(0.0, timeout_s - self.spin_s)
        try:
            events = self._poll.poll(timeout_s * 1000.0)
        except InterruptedError:
            return b""
        if not events:
            return b""
        try:
            data = self._sock.recv(_READ_CHUNK)
        except (BlockingIOError, TimeoutError):
            return b""
        except OSError as exc:
            raise self._lost("read", describe_os_error(exc)) from exc
        if not data:
            raise self._lost("read", "socket disconnected (the server closed the connection or exited)")
        return data

    def _close(self) -> None:
        try:
            self._port.close()
        except (serial.SerialException, OSError):
            pass


class PySerialTransport(TransportBase):
    """Any other pyserial URL, read through pyserial's own ``read`` with a timeout."""

    kind = "pyserial"

    def __init__(self, url: str, port: serial.SerialBase) -> None:
        super().__init__(url)
        self._port = port
        self._timeout: float | None = port.timeout

    def _set_timeout(self, timeout_s: float) -> None:
        if self._timeout != timeout_s:
            self._port.timeout = timeout_s
            self._timeout = timeout_s

    def _write(self, data: bytes) -> None:
        try:
            self._port.write(data)
        except serial.SerialTimeoutException as exc:
            raise BridgeTimeoutError(f"{self.url}: write timed out") from exc
        except (serial.SerialException, OSError) as exc:
            raise self._lost("write", str(exc)) from exc

    def _read(self, timeout_s: float) -> bytes:
        try:
            self._set_timeout(timeout_s)
            first = self._port.read(1)
            if not first:
                return b""
            self._set_timeout(0)
            waiting = self._port.in_waiting
            rest = self._port.read(waiting) if waiting else b""
        except (serial.SerialException, OSError) as exc:
            raise self._lost("read", str(exc)) from exc
        return bytes(first) + bytes(rest)

    def _close(self) -> None:
        try:
            self._port.close()
        except (serial.SerialException, OSError):
            pass
