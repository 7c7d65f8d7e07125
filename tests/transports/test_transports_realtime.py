"""Real-time serving aids: the spin wait before a due poll, its lateness record, process settings."""

from __future__ import annotations

import gc
import os
import time

import pytest

from firmware_sim.echo import PacedEchoDevice
from firmware_sim.serve import serve_pty, serve_tcp
from firmware_sim.testing import read_exactly, serve_in_thread
from piezo_hil.hal.rt import apply_realtime
from piezo_hil.hal.transports.serial import open_serial


@pytest.mark.parametrize("serve", [serve_pty, serve_tcp], ids=["pty", "tcp"])
def test_spinning_server_runs_the_paced_device_and_logs_its_lateness(serve) -> None:
    """With spin_s the server still answers input and ticks; on link loss it logs tick lateness."""
    dev = PacedEchoDevice(rate_hz=1000.0)
    logs: list[str] = []
    with serve_in_thread(serve, dev, log=logs.append, spin_s=3e-4) as url:
        t = open_serial(url)
        t.write(bytes(16))                       # the first host byte starts the device's clock
        first = read_exactly(t, 16 * 20, timeout_s=5.0)   # 20 ticks' samples at 1 kHz
        assert len(first) >= 320
        t.close()
        deadline = time.monotonic() + 5.0
        while not any("poll lateness" in line for line in logs) and time.monotonic() < deadline:
            time.sleep(0.01)
    seqs = [int.from_bytes(first[i:i + 4], "little") for i in range(0, 320, 16)]
    assert seqs == sorted(seqs) and seqs[-1] - seqs[0] >= 19   # one sample per tick, in order
    (line,) = [ln for ln in logs if "poll lateness" in ln]
    n = int(line.split("poll lateness n=")[1].split()[0])
    assert n >= 10                                # one record per due poll (late ticks share one)
    assert "p99=" in line and "max=" in line


def test_apply_realtime_pins_freezes_and_reports_what_failed() -> None:
    before = os.sched_getaffinity(0)
    was_enabled = gc.isenabled()
    cpu = min(before)
    try:
        s = apply_realtime(cpu=cpu, gc_off=True, timer_slack_ns=1)
        assert os.sched_getaffinity(0) == {cpu}
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        assert any("pinned" in a for a in s.applied) and any("gc" in a for a in s.applied)
        bad = apply_realtime(cpu=10_000)           # no such CPU: reported, not raised
        assert bad.failed and "10000" in bad.failed[0] and not bad.applied
        assert "NOT applied" in bad.describe()
    finally:
        os.sched_setaffinity(0, before)
        gc.unfreeze()
        if was_enabled:
            gc.enable()


@pytest.mark.parametrize("serve", [serve_pty, serve_tcp], ids=["pty", "tcp"])
def test_spinning_host_transport_reads_replies_and_still_sees_a_hang_up(serve) -> None:
    from firmware_sim.echo import EchoDevice
    from piezo_hil.errors import BridgeConnectionError

    with serve_in_thread(serve, EchoDevice()) as url:
        t = open_serial(url + "?spin_us=300")
        assert t.spin_s == pytest.approx(3e-4)  # type: ignore[attr-defined]
        for k in range(50):
            t.write(bytes([k + 1]) * 16)
            assert read_exactly(t, 16) == bytes([k + 1]) * 16
        assert t.read(0.001) == b""            # nothing more: spin, then poll, then empty
    with pytest.raises(BridgeConnectionError):  # the server is gone: a lost link, spin or not
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            t.write(b"x" * 16)
            t.read(0.05)
    t.close()


@pytest.mark.parametrize("url", ["socket://127.0.0.1:1?spin_us=abc", "serial:///dev/null?spin_us=-5",
                                 "loop://?spin_us=10"])
def test_bad_spin_option_is_a_config_error_naming_it(url: str) -> None:
    from piezo_hil.errors import ConfigError

    with pytest.raises(ConfigError, match="spin_us"):
        open_serial(url)
