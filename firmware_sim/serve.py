"""Serving a byte device the way a bridge board is reached: on a pty or a loopback TCP port.

Each server drives one :class:`ByteDevice` (docs/architecture.md):

* input from the host -> ``device.receive(data, now)``, whose answer is sent back;
* no input -> ``device.poll(now)`` again within ``device.poll_interval_s()`` (real-time ticks,
  watchdog); the loop sleeps in ``select()`` until then, so an idle lockstep device costs no CPU;
* the host went away (pty follower closed, TCP peer disconnected) -> ``device.link_lost(now)``.

``now`` is ``time.monotonic()``. The pty server prints nothing itself: the caller gets the
follower's path through ``on_ready`` (``python -m firmware_sim serve --pty`` prints it), and
pyserial opens that path like ``/dev/ttyACM0``.

While no host holds the pty open, Linux reports a hang-up on the leader at once, so the pty
server then checks every ``idle_check_s`` (10 ms) for a host to appear: only the first frame of
a session can wait that long. A pty gives no event for a host opening it, only for the last
host closing it; so a host that closes the port and reopens it before this process is scheduled
again is seen as one session (no ``link_lost``). TCP has no such gap: every connection is one.
"""

from __future__ import annotations

import errno
import math
import os
import pty
import select
import socket
import sys
import termios
import time
import tty
from array import array
from collections.abc import Callable
from typing import Any, Protocol, TextIO, runtime_checkable

__all__ = ["ByteDevice", "serve_pty", "serve_tcp", "ServerStats"]

_READ_CHUNK = 65536
_MAX_PENDING = 4 * 1024 * 1024  # bytes held for a host that does not read; older output is dropped
_MAX_WAIT_S = 0.5  # upper bound of one wait, so that `stop` is seen
_MAX_LATENESS = 500_000  # poll lateness samples kept per session (4 MB; sorted once at link loss)


@runtime_checkable
class ByteDevice(Protocol):
    """What every server (pty, TCP, emulated USB) drives."""

    def receive(self, data: bytes, now_s: float) -> bytes: ...

    def poll(self, now_s: float) -> bytes: ...

    def poll_interval_s(self) -> float: ...

    def link_lost(self, now_s: float) -> None: ...


class ServerStats:
    """Counters a server keeps (printed to the log when it stops)."""

    def __init__(self) -> None:
        self.sessions = 0
        self.links_lost = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.dropped_out = 0
        self.refused = 0

    def __repr__(self) -> str:
        return (
            f"sessions={self.sessions} links_lost={self.links_lost} bytes_in={self.bytes_in} "
            f"bytes_out={self.bytes_out} dropped_out={self.dropped_out} refused={self.refused}"
        )


class _Pump:
    """The device side of one server: schedules polls and holds output not yet written."""

    def __init__(self, device: ByteDevice, stats: ServerStats, log: Callable[[str], None],
                 spin_s: float = 0.0) -> None:
        self.device = device
        self.stats = stats
        self.log = log
        self.out = bytearray()
        self.spin_s = spin_s
        self.last_input_s = -math.inf
        self.next_poll_s = time.monotonic() + self._interval()
        self.lateness = array("d")   # s by which each due poll (a real-time tick) ran late

    def wait(self, rlist: list[Any], wlist: list[Any]) -> list[Any]:
        """``select`` until input, writability or the next poll; returns the readable list.

        With ``spin_s`` > 0 the last ``spin_s`` before a poll is spent polling the descriptors
        without sleeping, so the poll runs on time even when waking from a sleep would be late
        (a real-time tick), and input that arrives just before it is read before it; and so is
        the first ``spin_s`` after each input, when the host's next frame is likely to follow
        at once (lockstep servo), so that answering it costs no wake-up.
        """
        now = time.monotonic()
        wait = self.wait_s(now)
        spin = self.spin_s
        if spin <= 0.0 or wlist:
            return select.select(rlist, wlist, [], wait)[0]
        clock = time.monotonic
        if now - self.last_input_s < spin:
            # just answered the host: its next request is likely within spin_s (lockstep servo)
            until = min(self.last_input_s + spin, self.next_poll_s)
            while True:
                readable = select.select(rlist, wlist, [], 0.0)[0]
                if readable:
                    return readable
                now = clock()
                if now >= until:
                    break
            wait = self.wait_s(now)
        if wait >= _MAX_WAIT_S:
            return select.select(rlist, wlist, [], wait)[0]
        if wait > spin:
            readable = select.select(rlist, wlist, [], wait - spin)[0]
            if readable:
                return readable
        due = self.next_poll_s
        while True:
            readable = select.select(rlist, wlist, [], 0.0)[0]
            if readable or clock() >= due:
                return readable

    def lateness_text(self) -> str:
        """Percentiles of how late the due polls ran (the emulator's own tick jitter)."""
        lat = sorted(self.lateness)
        n = len(lat)
        if n == 0:
            return "no timed polls"

        def pct(q: float) -> float:
            return lat[min(n - 1, int(q * n))] * 1e6

        over = [sum(1 for x in lat if x > lim) for lim in (250e-6, 500e-6, 1e-3)]
        return (f"poll lateness n={n} p50={pct(0.5):.1f} p99={pct(0.99):.1f} p99.9={pct(0.999):.1f} "
                f"max={lat[-1] * 1e6:.1f} us; late >0.25/0.5/1 ms: {over[0]}/{over[1]}/{over[2]}")

    def _interval(self) -> float:
        dt = float(self.device.poll_interval_s())
        return dt if dt >= 0.0 else 0.0

    def wait_s(self, now_s: float) -> float:
        """How long the server may sleep before the device must be polled (capped)."""
        if math.isinf(self.next_poll_s):
            return _MAX_WAIT_S
        return min(_MAX_WAIT_S, max(0.0, self.next_poll_s - now_s))

    def _queue(self, data: bytes, connected: bool) -> None:
        if not data or not connected:
            return
        self.out += data
        if len(self.out) > _MAX_PENDING:
            drop = len(self.out) - _MAX_PENDING
            del self.out[:drop]
            self.stats.dropped_out += drop
            self.log(f"host does not read: dropped {drop} bytes of output")

    def receive(self, data: bytes, now_s: float, connected: bool = True) -> None:
        self.last_input_s = now_s
        self.stats.bytes_in += len(data)
        self._queue(self.device.receive(data, now_s), connected)
        self.next_poll_s = now_s + self._interval()

    def maybe_poll(self, now_s: float, connected: bool) -> None:
        if now_s >= self.next_poll_s:
            if len(self.lateness) < _MAX_LATENESS:
                self.lateness.append(now_s - self.next_poll_s)
            self._queue(self.device.poll(now_s), connected)
            self.next_poll_s = now_s + self._interval()

    def lost(self, now_s: float, why: str) -> None:
        self.stats.links_lost += 1
        self.out.clear()
        self.device.link_lost(now_s)
        self.next_poll_s = now_s + self._interval()
        self.log(f"link lost: {why}; {self.lateness_text()}")
        self.lateness = array("d")


def _stderr_log(msg: str) -> None:
    print(f"firmware_sim serve: {msg}", file=sys.stderr, flush=True)


def _write_some(fd_write: Callable[[bytes], int], out: bytearray, stats: ServerStats) -> None:
    """Write as much of ``out`` as the descriptor takes now (non-blocking)."""
    while out:
        try:
            n = fd_write(bytes(out))
        except BlockingIOError:
            return
        if n <= 0:
            return
        del out[:n]
        stats.bytes_out += n


def serve_pty(
    device: ByteDevice,
    *,
    on_ready: Callable[[str], None],
    stop: Callable[[], bool] = lambda: False,
    log: Callable[[str], None] = _stderr_log,
    idle_check_s: float = 0.01,
    spin_s: float = 0.0,
) -> ServerStats:
    """Serve ``device`` on a new pseudo-terminal until ``stop()`` is true.

    ``on_ready(path)`` is called with the follower's path (``/dev/pts/N``) once the pty exists.
    Hosts may open and close that path any number of times; each close is a lost link.
    ``spin_s``: poll without sleeping for this long before each due device poll (see ``_Pump.wait``).
    """
    stats = ServerStats()
    leader, follower = pty.openpty()
    tty.setraw(follower)
    path = os.ttyname(follower)
    # The host's open() is what keeps the follower side alive; holding our own copy would
    # hide the host's hang-up from us.
    os.close(follower)
    os.set_blocking(leader, False)
    pump = _Pump(device, stats, log, spin_s)
    connected = False

    def hang_up(now_s: float, why: str) -> None:
        nonlocal connected
        if connected:
            connected = False
            pump.lost(now_s, why)
            try:
                termios.tcflush(leader, termios.TCIOFLUSH)
            except termios.error:
                pass

    def write_out() -> None:
        try:
            _write_some(lambda b: os.write(leader, b), pump.out, stats)
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            hang_up(time.monotonic(), "the host closed the port")

    # select() rather than poll(): its timeout has microsecond resolution, poll()'s only
    # millisecond, and a real-time device at kHz rates needs the finer one.
    try:
        on_ready(path)
        while not stop():
            readable = pump.wait([leader], [leader] if pump.out else [])
            now = time.monotonic()
            hung_up = False
            if readable:
                try:
                    data = os.read(leader, _READ_CHUNK)
                except BlockingIOError:
                    data = None
                except OSError as exc:
                    if exc.errno != errno.EIO:
                        raise
                    data = b""
                if data:
                    if not connected:
                        connected = True
                        stats.sessions += 1
                        log(f"host connected on {path}")
                    pump.receive(data, now)
                    write_out()
                elif data == b"":
                    hung_up = True  # EIO on the leader: no host holds the follower open
            if hung_up:
                hang_up(now, "the host closed the port")
                pump.maybe_poll(now, connected)
                time.sleep(min(idle_check_s, pump.wait_s(time.monotonic())))
                continue
            if not connected and not readable:
                # the leader no longer reports a hang-up: a host has opened the follower
                connected = True
                stats.sessions += 1
                log(f"host connected on {path}")
            pump.maybe_poll(now, connected)
            if pump.out:
                write_out()
    finally:
        os.close(leader)
        log(f"pty server stopped: {stats}")
    return stats


def serve_tcp(
    device: ByteDevice,
    *,
    port: int = 0,
    host: str = "127.0.0.1",
    on_ready: Callable[[int], None],
    stop: Callable[[], bool] = lambda: False,
    log: Callable[[str], None] = _stderr_log,
    spin_s: float = 0.0,
) -> ServerStats:
    """Serve ``device`` on a TCP port (0: the OS picks one) until ``stop()`` is true.

    ``on_ready(port)`` is called with the bound port. One host at a time: a second
    connection while one is active is accepted and closed at once (the host sees
    "socket disconnected"). TCP_NODELAY is set on every connection. ``spin_s`` as for
    :func:`serve_pty`.
    """
    stats = ServerStats()
    lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    lsock.bind((host, port))
    lsock.listen(4)
    lsock.setblocking(False)
    bound = lsock.getsockname()[1]
    pump = _Pump(device, stats, log, spin_s)
    client: socket.socket | None = None

    def drop_client(now_s: float, why: str) -> None:
        nonlocal client
        if client is None:
            return
        client.close()
        client = None
        pump.lost(now_s, why)

    def write_out() -> None:
        if client is not None and pump.out:
            try:
                _write_some(client.send, pump.out, stats)
            except OSError:
                drop_client(time.monotonic(), "the host disconnected while we wrote")

    try:
        on_ready(bound)
        while not stop():
            rlist: list[socket.socket] = [lsock] if client is None else [lsock, client]
            wlist = [client] if client is not None and pump.out else []
            readable = pump.wait(rlist, wlist)
            now = time.monotonic()
            if client is not None and client in readable:
                try:
                    data = client.recv(_READ_CHUNK)
                except BlockingIOError:
                    data = None
                except OSError as exc:
                    drop_client(now, f"socket error ({errno.errorcode.get(exc.errno or 0, exc)})")
                    data = None
                if data == b"":
                    drop_client(now, "the host disconnected")
                elif data:
                    pump.receive(data, now)
                    write_out()
            if lsock in readable:
                try:
                    conn, peer = lsock.accept()
                except BlockingIOError:
                    conn = None
                if conn is not None and client is not None:
                    stats.refused += 1
                    log(f"refused {peer[0]}:{peer[1]}: one host at a time")
                    conn.close()
                elif conn is not None:
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    conn.setblocking(False)
                    client = conn
                    stats.sessions += 1
                    log(f"host connected from {peer[0]}:{peer[1]}")
            pump.maybe_poll(now, client is not None)
            write_out()
    finally:
        if client is not None:
            client.close()
        lsock.close()
        log(f"tcp server stopped: {stats}")
    return stats


def print_ready(line: str, stream: TextIO | None = None) -> None:
    """Print the first line a parent process waits for (path or port) and flush it."""
    out = stream if stream is not None else sys.stdout
    out.write(f"{line}\n")
    out.flush()
