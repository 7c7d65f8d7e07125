"""pty and socket transports against an echo device served in a separate process."""

from __future__ import annotations

import os
import random
import socket
import time

import pytest

from firmware_sim.testing import read_exactly, serve_pty, serve_tcp
from piezo_hil.errors import BridgeConnectionError, ConfigError
from piezo_hil.hal.transports.base import Transport
from piezo_hil.hal.transports.serial import SerialTransport, SocketTransport, open_serial


def test_round_trips_are_byte_exact(echo_server) -> None:
    t = open_serial(echo_server.url)
    try:
        assert isinstance(t, Transport)
        rng = random.Random(7)
        for _ in range(200):
            frame = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
            t.write(frame)
            assert read_exactly(t, len(frame)) == frame
        assert t.bytes_written == t.bytes_read
    finally:
        t.close()


def test_large_transfer_survives_partial_reads_and_writes(echo_server) -> None:
    # 128 KiB is larger than a pty's buffer: both sides must cope with partial I/O
    payload = random.Random(3).randbytes(128 * 1024)
    t = open_serial(echo_server.url)
    try:
        got = bytearray()
        for i in range(0, len(payload), 4096):
            t.write(payload[i:i + 4096])
            got += t.read(0.0)
        got += read_exactly(t, len(payload) - len(got), timeout_s=20.0)
        assert bytes(got) == payload
    finally:
        t.close()


def test_read_times_out_with_empty_bytes(echo_server) -> None:
    t = open_serial(echo_server.url)
    try:
        t0 = time.monotonic()
        assert t.read(0.05) == b""
        assert time.monotonic() - t0 >= 0.04  # it waited, it did not return at once
    finally:
        t.close()


def test_url_forms_pick_the_right_transport(pty_echo, tcp_echo) -> None:
    path = pty_echo.ready_line
    for url in (pty_echo.url, path, f"serial://{path}?baudrate=921600"):
        t = open_serial(url)
        try:
            assert isinstance(t, SerialTransport)
            t.write(b"ping")
            assert read_exactly(t, 4) == b"ping"
        finally:
            t.close()
    t = open_serial(tcp_echo.url)
    try:
        assert isinstance(t, SocketTransport)
        # pyserial leaves Nagle on; the transport must have switched it off
        assert t._sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
    finally:
        t.close()


def test_pty_link_loss_says_the_device_process_is_gone(pty_echo) -> None:
    t = open_serial(pty_echo.url)
    t.write(b"hello")
    assert read_exactly(t, 5) == b"hello"
    pty_echo.kill()
    with pytest.raises(BridgeConnectionError) as info:
        # the first call after the kill may still see buffered state; the loss shows within two
        for _ in range(3):
            t.write(b"x")
            t.read(1.0)
    msg = str(info.value)
    assert pty_echo.url in msg
    assert "device process gone" in msg or "hung up" in msg
    assert t.closed
    with pytest.raises(BridgeConnectionError, match="after close"):
        t.write(b"y")


def test_socket_link_loss_says_socket_disconnected(tcp_echo) -> None:
    t = open_serial(tcp_echo.url)
    t.write(b"hello")
    assert read_exactly(t, 5) == b"hello"
    tcp_echo.kill()
    with pytest.raises(BridgeConnectionError) as info:
        for _ in range(3):
            t.read(1.0)
            t.write(b"x")
    assert "disconnected" in str(info.value)
    assert tcp_echo.url in str(info.value)


def test_close_and_reopen_is_a_new_session(echo_server) -> None:
    for i in range(3):
        t = open_serial(echo_server.url)
        t.write(f"session {i}".encode())
        assert read_exactly(t, 9) == f"session {i}".encode()
        t.close()
        t.close()  # idempotent
        with pytest.raises(BridgeConnectionError, match="after close"):
            t.read(0.01)
        # the server sees the close as a lost link and tells the device (before the next open:
        # a pty closed and reopened faster than the server is scheduled looks like one session)
        assert _wait_count(echo_server, "link lost", i + 1), echo_server.log()
    assert echo_server.log().count("host connected") == 3
    assert echo_server.alive()


def _wait_count(srv, text: str, n: int, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if srv.log().count(text) >= n:
            return srv.log().count(text) == n
        time.sleep(0.01)
    return False


def test_tcp_server_takes_one_host_at_a_time(tcp_echo) -> None:
    first = open_serial(tcp_echo.url)
    try:
        first.write(b"one")
        assert read_exactly(first, 3) == b"one"
        second = open_serial(tcp_echo.url)
        with pytest.raises(BridgeConnectionError, match="disconnected"):
            for _ in range(3):
                second.write(b"two")
                second.read(1.0)
        # the first host is not disturbed
        first.write(b"still")
        assert read_exactly(first, 5) == b"still"
    finally:
        first.close()
    assert "one host at a time" in tcp_echo.log()


@pytest.mark.parametrize("serve", [serve_pty, serve_tcp], ids=["pty", "tcp"])
def test_real_time_device_is_polled_while_the_host_is_silent(serve) -> None:
    # a ticking echo device emits one '.' per 10 ms from poll(): only a server that honours
    # poll_interval_s() delivers them while the host sends nothing
    with serve(echo=True, echo_tick_s=0.01) as srv:
        t = open_serial(srv.url)
        try:
            t.write(b"go")
            got = read_exactly(t, 2 + 10, timeout_s=10.0)
            assert got.startswith(b"go") or b"go" in got
            assert got.replace(b"go", b"") == b"." * (len(got) - 2)
        finally:
            t.close()


def test_opening_a_missing_port_is_a_clear_error(tmp_path) -> None:
    missing = tmp_path / "ttyACM9"
    with pytest.raises(BridgeConnectionError, match="no such port"):
        open_serial(f"serial://{missing}")


def test_opening_a_closed_tcp_port_is_a_clear_error() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(BridgeConnectionError, match="refused"):
        open_serial(f"socket://127.0.0.1:{port}")


def test_bad_serial_url_options_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="unknown option 'speed'"):
        open_serial("serial:///dev/ttyACM0?speed=9600")
    with pytest.raises(ConfigError, match="not an integer"):
        open_serial("serial:///dev/ttyACM0?baudrate=fast")
    with pytest.raises(ConfigError, match="names no port"):
        open_serial("serial://")


def test_other_pyserial_urls_work_through_pyserial_read() -> None:
    t = open_serial("loop://")
    try:
        t.write(b"loop")
        assert read_exactly(t, 4) == b"loop"
        assert t.read(0.02) == b""
    finally:
        t.close()


def test_server_reports_no_start_line_clearly() -> None:
    from firmware_sim.testing import ServerStartError, start_server
    import sys

    argv = [sys.executable, "-c", "import sys; sys.stderr.write('boom\\n'); sys.exit(3)"]
    with pytest.raises(ServerStartError, match="boom"):
        start_server(argv, lambda line: line, timeout_s=5.0)


def test_servers_exit_cleanly_on_sigterm(pty_echo) -> None:
    assert pty_echo.alive()
    assert pty_echo.stop() == 0
    assert "pty server stopped" in pty_echo.log()
    assert not os.path.exists(pty_echo.ready_line)  # the pty went with its server


def test_bridge_layer_url_options_pass_through(tcp_echo, pty_echo) -> None:
    # ?timeout= is the Bridge's reply timeout: the transports must accept and ignore it
    for url in (f"{tcp_echo.url}?timeout=2.5", f"{pty_echo.url}?timeout=2.5&baudrate=9600"):
        t = open_serial(url)
        try:
            t.write(b"opt")
            assert read_exactly(t, 3) == b"opt"
        finally:
            t.close()


def test_a_taken_tcp_port_is_a_clear_server_error(tcp_echo) -> None:
    import subprocess
    import sys

    port = tcp_echo.ready_line
    proc = subprocess.run([sys.executable, "-m", "firmware_sim", "serve", "--tcp", port, "--echo"],
                          capture_output=True, text=True, timeout=30,
                          cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert proc.returncode == 1
    assert f"cannot serve on 127.0.0.1:{port}" in proc.stderr and "in use" in proc.stderr


def test_a_held_serial_port_is_not_shared(pty_echo) -> None:
    first = open_serial(pty_echo.url)
    try:
        with pytest.raises(BridgeConnectionError, match="held by another process"):
            open_serial(pty_echo.url)
        first.write(b"mine")
        assert read_exactly(first, 4) == b"mine"
    finally:
        first.close()
