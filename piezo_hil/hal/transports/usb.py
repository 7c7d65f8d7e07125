"""USB transport: the bridge's vendor-specific interface with one bulk OUT and one bulk IN endpoint, via pyusb.

URLs:

* ``usb://1209:0001`` -- vendor and product id in hex (``usb://`` alone means the default
  1209:0001, the pid.codes test id the project uses as a placeholder until a board has its own);
* ``usb://1209:0001?serial=PHB-0042`` -- pick one board by its serial-number string;
* ``usb://1209:0001?emulated=1`` -- the emulated board of ``firmware_sim.usb`` on an in-process
  pyusb backend, built from the query: ``twin=p753_e501``, ``seed=N``, ``realtime=1``, or
  ``device=echo`` for a bare echo device.

A ``backend`` argument (any pyusb backend object) overrides the default one; without it
pyusb looks for libusb (Debian: ``libusb-1.0-0``; see docs/usb-and-serial-setup.md).

The bridge stream is COBS-framed, so the byte stream needs no USB transfer boundaries: a write is
one bulk OUT transfer; a reader thread keeps a bulk IN transfer pending and ``read`` returns
what has arrived.
"""

from __future__ import annotations

import array
import errno
import threading
from dataclasses import dataclass
from urllib.parse import parse_qsl, urlsplit

import usb.core
import usb.util

from piezo_hil.errors import BridgeConnectionError, BridgeTimeoutError, ConfigError
from piezo_hil.hal.transports.base import BRIDGE_URL_OPTIONS, TransportBase

__all__ = ["open_usb", "UsbTransport", "UsbUrl", "parse_usb_url", "DEFAULT_VID", "DEFAULT_PID"]

DEFAULT_VID = 0x1209
DEFAULT_PID = 0x0001
_VENDOR_CLASS = 0xFF
_READ_SIZE = 16384  # a multiple of every bulk max-packet size (64, 512, 1024)
_WRITE_TIMEOUT_MS = 2000
_READER_TIMEOUT_MS = 50  # the reader thread's bulk IN timeout: how soon it sees close()
_LIBUSB_ERROR_NO_DEVICE = -4
_QUERY_KEYS = ("serial", "emulated", "twin", "seed", "realtime", "device")


@dataclass(frozen=True)
class UsbUrl:
    """A parsed ``usb://`` URL."""

    vid: int = DEFAULT_VID
    pid: int = DEFAULT_PID
    serial: str | None = None
    emulated: bool = False
    twin: str = "p753_e501"
    seed: int = 0
    realtime: bool = False
    device: str = "firmware"  # or "echo" (emulated only)

    @property
    def id_text(self) -> str:
        return f"{self.vid:04x}:{self.pid:04x}"


def _flag(url: str, key: str, value: str) -> bool:
    low = value.strip().lower()
    if low in ("1", "true", "yes", "on", ""):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"USB URL {url!r}: {key}={value!r} must be 1/0 or true/false")


def parse_usb_url(url: str) -> UsbUrl:
    """``usb://VID:PID[?serial=...&emulated=1&twin=...&seed=N&realtime=1&device=echo]`` -> :class:`UsbUrl`."""
    parts = urlsplit(url)
    if parts.scheme != "usb":
        raise ConfigError(f"not a USB URL: {url!r} (expected usb://VID:PID, e.g. usb://1209:0001)")
    ident = (parts.netloc + parts.path).strip("/")
    vid, pid = DEFAULT_VID, DEFAULT_PID
    if ident:
        left, sep, right = ident.partition(":")
        if not sep:
            raise ConfigError(f"USB URL {url!r}: expected VID:PID in hex, e.g. usb://1209:0001")
        try:
            vid, pid = int(left, 16), int(right, 16)
        except ValueError:
            raise ConfigError(f"USB URL {url!r}: VID:PID must be hex numbers, e.g. usb://1209:0001") from None
        if not (0 <= vid <= 0xFFFF and 0 <= pid <= 0xFFFF):
            raise ConfigError(f"USB URL {url!r}: VID and PID are 16-bit (0000..ffff)")
    fields: dict[str, object] = {"vid": vid, "pid": pid}
    for key, value in parse_qsl(parts.query, keep_blank_values=True):
        if key in BRIDGE_URL_OPTIONS:
            continue  # read by the Bridge layer
        if key not in _QUERY_KEYS:
            raise ConfigError(f"USB URL {url!r}: unknown option {key!r} (allowed: {', '.join(_QUERY_KEYS)})")
        if key in ("emulated", "realtime"):
            fields[key] = _flag(url, key, value)
        elif key == "seed":
            try:
                fields["seed"] = int(value)
            except ValueError:
                raise ConfigError(f"USB URL {url!r}: seed={value!r} is not an integer") from None
        elif key == "device":
            if value not in ("firmware", "echo"):
                raise ConfigError(f"USB URL {url!r}: device={value!r} (allowed: firmware, echo)")
            fields["device"] = value
        else:
            fields[key] = value
    return UsbUrl(**fields)  # type: ignore[arg-type]


def _emulated_backend(spec: UsbUrl) -> object:
    from firmware_sim.usb import EmulatedUsbBackend

    if spec.device == "echo":
        from firmware_sim.echo import EchoDevice

        device = EchoDevice()
    else:
        try:
            from firmware_sim.firmware import make_device  # type: ignore[attr-defined]
        except ImportError as exc:
            raise BridgeConnectionError(f"usb emulation: the emulated firmware is not available ({exc})") from exc
        device = make_device(twin=spec.twin, seed=spec.seed, realtime=spec.realtime)
    kwargs = {"vid": spec.vid, "pid": spec.pid}
    if spec.serial is not None:
        kwargs["serial_number"] = spec.serial
    return EmulatedUsbBackend(device, **kwargs)


def open_usb(url: str, backend: object | None = None) -> UsbTransport:
    """Find the board named by ``url``, claim its vendor interface and return the transport.

    Raises :class:`BridgeConnectionError` when no backend (libusb) is installed, when no
    matching board is found, or when it cannot be opened (permissions: see the udev rule in
    docs/usb-and-serial-setup.md).
    """
    spec = parse_usb_url(url)
    if backend is None and spec.emulated:
        backend = _emulated_backend(spec)

    def match(dev: usb.core.Device) -> bool:
        if spec.serial is None:
            return True
        try:
            return usb.util.get_string(dev, dev.iSerialNumber) == spec.serial
        except (usb.core.USBError, ValueError):
            return False  # a board we may not open (permissions) cannot be the one asked for

    try:
        dev = usb.core.find(idVendor=spec.vid, idProduct=spec.pid, backend=backend, custom_match=match)
    except usb.core.NoBackendError as exc:
        raise BridgeConnectionError(
            f"cannot open {url}: pyusb found no USB backend. Install libusb (Debian/Ubuntu: "
            "`apt install libusb-1.0-0`), or use a serial:// or socket:// URL"
        ) from exc
    except usb.core.USBError as exc:
        raise BridgeConnectionError(f"cannot open {url}: enumerating USB devices failed: {exc}") from exc
    if dev is None:
        which = f" with serial {spec.serial!r}" if spec.serial else ""
        raise BridgeConnectionError(
            f"cannot open {url}: no USB device {spec.id_text}{which} found (is the board plugged in "
            "and powered? `lsusb` lists it; reading a serial number also needs the udev rule of "
            "docs/usb-and-serial-setup.md)"
        )
    return UsbTransport(url, dev)


class UsbTransport(TransportBase):
    """One claimed vendor interface with a bulk OUT and a bulk IN endpoint."""

    kind = "usb"

    def __init__(self, url: str, dev: usb.core.Device) -> None:
        super().__init__(url)
        self._dev = dev
        try:
            self._setup()
        except BridgeConnectionError:
            usb.util.dispose_resources(dev)
            self.closed = True
            raise
        except usb.core.USBError as exc:
            usb.util.dispose_resources(dev)
            self.closed = True
            hint = ""
            if exc.errno == errno.EACCES:
                hint = " (permission denied: install the udev rule of docs/usb-and-serial-setup.md)"
            elif exc.errno == errno.EBUSY:
                hint = " (the board is held by another program)"
            raise BridgeConnectionError(f"cannot open {url}: {exc}{hint}") from exc
        self._rx = bytearray()
        self._rx_error: usb.core.USBError | None = None
        self._rx_ready = threading.Condition()
        self._stopping = False
        self._reader = threading.Thread(target=self._read_loop, name=f"usb-in {url}", daemon=True)
        self._reader.start()

    def _setup(self) -> None:
        dev = self._dev
        # Always (re)select the configuration: on a configured board libusb makes this a light
        # reset, which is how the firmware learns a new host session starts.
        dev.set_configuration()
        cfg = dev.get_active_configuration()
        intf = usb.util.find_descriptor(cfg, bInterfaceClass=_VENDOR_CLASS)
        if intf is None:
            raise BridgeConnectionError(f"cannot open {self.url}: the device has no vendor-specific (class 0xFF) interface")
        number = intf.bInterfaceNumber
        try:
            if dev.is_kernel_driver_active(number):
                dev.detach_kernel_driver(number)
        except (NotImplementedError, usb.core.USBError):
            pass
        usb.util.claim_interface(dev, number)
        self._intf = number

        def bulk(direction: int) -> usb.core.Endpoint | None:
            return usb.util.find_descriptor(
                intf,
                custom_match=lambda e: usb.util.endpoint_type(e.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
                and usb.util.endpoint_direction(e.bEndpointAddress) == direction,
            )

        ep_out, ep_in = bulk(usb.util.ENDPOINT_OUT), bulk(usb.util.ENDPOINT_IN)
        if ep_out is None or ep_in is None:
            raise BridgeConnectionError(f"cannot open {self.url}: the vendor interface lacks a bulk OUT and IN endpoint pair")
        self._ep_out = ep_out.bEndpointAddress
        self._ep_in = ep_in.bEndpointAddress
        self.max_packet = int(ep_in.wMaxPacketSize)

    @property
    def device(self) -> usb.core.Device:
        """The pyusb device (for its descriptors: ``serial_number``, ``product``...)."""
        return self._dev

    def _is_gone(self, exc: usb.core.USBError) -> bool:
        return exc.errno in (errno.ENODEV, errno.ENOENT, errno.ESHUTDOWN) or exc.backend_error_code == _LIBUSB_ERROR_NO_DEVICE

    def _write(self, data: bytes) -> None:
        try:
            n = self._dev.write(self._ep_out, data, _WRITE_TIMEOUT_MS)
        except usb.core.USBTimeoutError as exc:
            raise BridgeTimeoutError(
                f"usb link {self.url}: the board took no data for {_WRITE_TIMEOUT_MS} ms (bulk OUT 0x{self._ep_out:02x})"
            ) from exc
        except usb.core.USBError as exc:
            if self._is_gone(exc):
                raise self._lost("write", f"USB device disconnected ({exc})") from exc
            raise self._lost("write", f"bulk OUT failed: {exc}") from exc
        if n != len(data):
            raise self._lost("write", f"short bulk OUT transfer: {n} of {len(data)} bytes")

    def _read_loop(self) -> None:
        """Keep one bulk IN read pending, as a USB host should: what arrives waits in ``_rx``.

        libusb has no zero-timeout read (0 ms means "forever"), so without this thread
        ``read(0.0)`` would cost a millisecond; with it, ``read`` waits on a condition with an
        exact timeout. The thread ends on close or on the first transfer error.
        """
        buf = array.array("B", bytes(_READ_SIZE))
        while not self._stopping:
            try:
                n = self._dev.read(self._ep_in, buf, _READER_TIMEOUT_MS)
            except usb.core.USBTimeoutError:
                continue
            except usb.core.USBError as exc:
                with self._rx_ready:
                    if not self._stopping:
                        self._rx_error = exc
                    self._rx_ready.notify_all()
                return
            except Exception as exc:  # noqa: BLE001 - a backend bug must surface as a lost link, not vanish
                with self._rx_ready:
                    if not self._stopping:
                        self._rx_error = usb.core.USBError(f"reader stopped: {type(exc).__name__}: {exc}", None, None)
                    self._rx_ready.notify_all()
                return
            if n:
                with self._rx_ready:
                    self._rx += buf[:n].tobytes()
                    self._rx_ready.notify_all()

    def _read(self, timeout_s: float) -> bytes:
        with self._rx_ready:
            if not self._rx and self._rx_error is None and timeout_s > 0:
                self._rx_ready.wait(timeout_s)
            if self._rx:
                data = bytes(self._rx)
                self._rx.clear()
                return data
            exc = self._rx_error
        if exc is not None:
            if self._is_gone(exc):
                raise self._lost("read", f"USB device disconnected ({exc})") from exc
            raise self._lost("read", f"bulk IN failed: {exc}") from exc
        return b""

    def _close(self) -> None:
        self._stopping = True
        reader = getattr(self, "_reader", None)
        if reader is not None and reader is not threading.current_thread():
            reader.join(timeout=2 * _READER_TIMEOUT_MS / 1000.0)
        try:
            usb.util.release_interface(self._dev, self._intf)
        except (usb.core.USBError, AttributeError):
            pass
        try:
            usb.util.dispose_resources(self._dev)
        except usb.core.USBError:
            pass
