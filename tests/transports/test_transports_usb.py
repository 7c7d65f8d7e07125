"""The USB transport through pyusb, against the emulated pyusb backend (no libusb needed)."""

from __future__ import annotations

import random
import struct
import time

import pytest
import usb.core
import usb.util

from firmware_sim.echo import EchoDevice
from firmware_sim.testing import read_exactly
from firmware_sim.usb import DEFAULT_PID, DEFAULT_VID, EP_IN, EP_OUT, EmulatedUsbBackend
from piezo_hil.errors import BridgeConnectionError, ConfigError
from piezo_hil.hal.transports.base import Transport
from piezo_hil.hal.transports.usb import open_usb, parse_usb_url


@pytest.fixture
def backend() -> EmulatedUsbBackend:
    return EmulatedUsbBackend(EchoDevice(), serial_number="PHB-TEST-7")


def test_pyusb_enumerates_the_emulated_board(backend: EmulatedUsbBackend) -> None:
    dev = usb.core.find(idVendor=DEFAULT_VID, idProduct=DEFAULT_PID, backend=backend)
    assert dev is not None
    assert (dev.idVendor, dev.idProduct) == (0x1209, 0x0001)
    # iterating the descriptor tree ends (the getters raise IndexError past the last entry)
    configs = list(dev)
    assert len(configs) == 1
    interfaces = list(configs[0])
    assert [(i.bInterfaceNumber, i.bInterfaceClass) for i in interfaces] == [(0, 0xFF)]
    eps = [(e.bEndpointAddress, usb.util.endpoint_type(e.bmAttributes)) for e in interfaces[0]]
    assert eps == [(EP_OUT, usb.util.ENDPOINT_TYPE_BULK), (EP_IN, usb.util.ENDPOINT_TYPE_BULK)]
    # string descriptors come through ctrl_transfer(GET_DESCRIPTOR)
    assert dev.serial_number == "PHB-TEST-7"
    assert dev.manufacturer == "piezo-hil"
    assert "bridge" in dev.product
    # the raw device descriptor agrees with the fields pyusb reports
    raw = bytes(dev.ctrl_transfer(0x80, 0x06, 0x0100, 0, 18))
    length, dtype, bcd_usb, _c, _s, _p, mps0, vid, pid = struct.unpack_from("<BBHBBBBHH", raw)
    assert (length, dtype, bcd_usb, mps0, vid, pid) == (18, 1, 0x0200, 64, 0x1209, 0x0001)
    total = bytes(dev.ctrl_transfer(0x80, 0x06, 0x0200, 0, 255))
    assert len(total) == struct.unpack_from("<H", total, 2)[0] == 32
    with pytest.raises(usb.core.USBError):
        dev.ctrl_transfer(0x80, 0x06, 0x0300 | 9, 0x0409, 255)  # no string 9: the board stalls
    usb.util.dispose_resources(dev)


def test_bulk_round_trips_are_byte_exact(backend: EmulatedUsbBackend) -> None:
    t = open_usb("usb://1209:0001", backend=backend)
    try:
        assert isinstance(t, Transport)
        rng = random.Random(11)
        for _ in range(300):
            frame = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 600)))
            t.write(frame)
            assert read_exactly(t, len(frame)) == frame
        assert backend.bulk_out_bytes == backend.bulk_in_bytes == t.bytes_written
    finally:
        t.close()


def test_read_times_out_with_empty_bytes(backend: EmulatedUsbBackend) -> None:
    t = open_usb("usb://1209:0001", backend=backend)
    try:
        t0 = time.monotonic()
        assert t.read(0.03) == b""
        assert time.monotonic() - t0 >= 0.025
        assert t.read(0.0) == b""  # 0 s must not become libusb's "wait forever"
    finally:
        t.close()


def test_serial_number_selects_the_board(backend: EmulatedUsbBackend) -> None:
    t = open_usb("usb://1209:0001?serial=PHB-TEST-7", backend=backend)
    t.close()
    with pytest.raises(BridgeConnectionError, match="serial 'PHB-OTHER'"):
        open_usb("usb://1209:0001?serial=PHB-OTHER", backend=backend)
    with pytest.raises(BridgeConnectionError, match="no USB device 1209:0002"):
        open_usb("usb://1209:0002", backend=backend)


def test_one_session_at_a_time_and_reopen(backend: EmulatedUsbBackend) -> None:
    t = open_usb("usb://", backend=backend)  # the default VID:PID
    t.write(b"first")
    assert read_exactly(t, 5) == b"first"
    t.write(b"left behind")  # an answer the host never reads
    with pytest.raises(BridgeConnectionError, match="busy"):
        open_usb("usb://1209:0001", backend=backend)
    t.close()
    t.close()
    with pytest.raises(BridgeConnectionError, match="after close"):
        t.write(b"x")
    t2 = open_usb("usb://1209:0001", backend=backend)
    try:
        # a new session: the device was told the last host went away, and stale output is gone
        assert backend.device.links_lost >= 2
        assert t2.read(0.01) == b""
        t2.write(b"second")
        assert read_exactly(t2, 6) == b"second"
        assert backend.sessions == 2
    finally:
        t2.close()


def test_unplug_is_a_clear_lost_link(backend: EmulatedUsbBackend) -> None:
    t = open_usb("usb://1209:0001", backend=backend)
    t.write(b"hi")
    assert read_exactly(t, 2) == b"hi"
    before = backend.device.links_lost
    backend.unplug()
    assert backend.device.links_lost == before + 1  # the firmware goes safe on a bus disconnect
    with pytest.raises(BridgeConnectionError, match="USB device disconnected") as info:
        t.read(0.1)
    assert "usb://1209:0001" in str(info.value)
    assert t.closed
    with pytest.raises(BridgeConnectionError, match="no USB device"):
        open_usb("usb://1209:0001", backend=backend)
    backend.plug()
    t = open_usb("usb://1209:0001", backend=backend)
    t.write(b"back")
    assert read_exactly(t, 4) == b"back"
    t.close()


def test_real_time_device_ticks_reach_a_waiting_bulk_read() -> None:
    backend = EmulatedUsbBackend(EchoDevice(tick_s=0.005))
    t = open_usb("usb://1209:0001", backend=backend)
    try:
        got = read_exactly(t, 5, timeout_s=5.0)  # nothing written: only poll() produces these
        assert len(got) >= 5 and set(got) == {ord(".")}  # a slow reader may collect a sixth tick too
    finally:
        t.close()


def test_emulated_url_builds_its_own_backend() -> None:
    t = open_usb("usb://1209:0001?emulated=1&device=echo&serial=PHB-URL")
    try:
        assert t.device.serial_number == "PHB-URL"
        t.write(b"emu")
        assert read_exactly(t, 3) == b"emu"
    finally:
        t.close()


def test_no_libusb_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_backend(*args: object, **kwargs: object) -> None:
        raise usb.core.NoBackendError("No backend available")

    monkeypatch.setattr(usb.core, "find", no_backend)
    with pytest.raises(BridgeConnectionError, match="libusb-1.0-0"):
        open_usb("usb://1209:0001")


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("usb://12345", "VID:PID"),
        ("usb://zz:01", "hex"),
        ("usb://1209:10000", "16-bit"),
        ("usb://1209:0001?speed=high", "unknown option 'speed'"),
        ("usb://1209:0001?seed=x", "seed"),
        ("usb://1209:0001?device=modem", "device"),
        ("serial:///dev/ttyACM0", "not a USB URL"),
    ],
)
def test_bad_usb_urls_are_config_errors(url: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_usb_url(url)


def test_url_fields_parse() -> None:
    spec = parse_usb_url("usb://abcd:ef01?serial=S1&emulated=1&twin=other&seed=4&realtime=1")
    assert (spec.vid, spec.pid, spec.serial, spec.emulated, spec.twin, spec.seed, spec.realtime) == (
        0xABCD, 0xEF01, "S1", True, "other", 4, True)


def test_bridge_layer_timeout_option_is_accepted() -> None:
    assert parse_usb_url("usb://1209:0001?timeout=2&serial=X").serial == "X"
