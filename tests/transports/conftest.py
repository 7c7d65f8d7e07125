"""Fixtures for transport tests: echo servers in their own processes, always stopped."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from firmware_sim.testing import ServerHandle, serve_pty, serve_tcp


@pytest.fixture
def pty_echo() -> Iterator[ServerHandle]:
    """A pty echo server in a separate process; ``.url`` is ``serial:///dev/pts/N``."""
    with serve_pty(echo=True) as srv:
        yield srv


@pytest.fixture
def tcp_echo() -> Iterator[ServerHandle]:
    """A loopback TCP echo server in a separate process; ``.url`` is ``socket://127.0.0.1:PORT``."""
    with serve_tcp(echo=True) as srv:
        yield srv


@pytest.fixture(params=["pty", "tcp"])
def echo_server(request: pytest.FixtureRequest) -> Iterator[ServerHandle]:
    """Each stream server in turn (pty, then TCP), serving an echo device."""
    serve = serve_pty if request.param == "pty" else serve_tcp
    with serve(echo=True) as srv:
        yield srv
