"""The bridge as a USB device, emulated as a pyusb backend.

``EmulatedUsbBackend(device)`` is a ``usb.backend.IBackend`` that pyusb drives exactly as it
drives libusb: ``usb.core.find(idVendor=..., idProduct=..., backend=b)``, ``set_configuration``,
``claim_interface``, bulk ``write``/``read`` and string descriptors through ``ctrl_transfer``.
So the host code that talks to a real board through libusb is the code under test here.

The emulated board (what a microcontroller firmware would enumerate as):

* device 1209:0001 (pid.codes test VID:PID, a placeholder until the board has its own),
  full speed, class 0 (per interface), one configuration, 100 mA;
* interface 0, class 0xFF (vendor specific), two bulk endpoints: OUT 0x01 (host -> bridge)
  and IN 0x81 (bridge -> host), 64-byte packets;
* strings: 1 manufacturer, 2 product, 3 serial number, 4 interface name; LANGID 0x0409.

Bytes written to OUT go to ``device.receive``; what the device answers waits in the IN FIFO
until the host reads it. The backend has no thread of its own: the device is polled on every backend call, and a
``bulk_read`` with nothing to give waits on a condition (sleeping, not spinning) until the
device's next poll is due, a ``bulk_write`` from another thread queues an answer, or the
timeout passes; a host that keeps one bulk IN read pending (as ``UsbTransport`` does, from its
reader thread) therefore also paces a real-time device. ``SET_CONFIGURATION`` starts a new session (the device is
told ``link_lost`` first, as a bus reset would), and ``unplug()`` makes every later call fail
with ``LIBUSB_ERROR_NO_DEVICE`` as a pulled cable does.
"""

from __future__ import annotations

import array
import errno
import math
import threading
import time
from dataclasses import dataclass, field

import usb.backend
import usb.core

from firmware_sim.serve import ByteDevice

__all__ = ["EmulatedUsbBackend", "DEFAULT_VID", "DEFAULT_PID", "EP_OUT", "EP_IN", "INTERFACE_CLASS_VENDOR"]

DEFAULT_VID = 0x1209
DEFAULT_PID = 0x0001
EP_OUT = 0x01
EP_IN = 0x81
INTERFACE_CLASS_VENDOR = 0xFF
MAX_PACKET = 64

# libusb error codes (libusb.h)
_LIBUSB_ERROR_IO = -1
_LIBUSB_ERROR_INVALID_PARAM = -2
_LIBUSB_ERROR_NO_DEVICE = -4
_LIBUSB_ERROR_BUSY = -6
_LIBUSB_ERROR_TIMEOUT = -7
_LIBUSB_ERROR_PIPE = -9

_GET_STATUS = 0x00
_GET_DESCRIPTOR = 0x06
_GET_CONFIGURATION = 0x08
_DESC_DEVICE = 1
_DESC_CONFIG = 2
_DESC_STRING = 3
_MAX_IN_FIFO = 4 * 1024 * 1024


@dataclass
class _DeviceDescriptor:
    idVendor: int
    idProduct: int
    bLength: int = 18
    bDescriptorType: int = _DESC_DEVICE
    bcdUSB: int = 0x0200
    bDeviceClass: int = 0x00
    bDeviceSubClass: int = 0x00
    bDeviceProtocol: int = 0x00
    bMaxPacketSize0: int = 64
    bcdDevice: int = 0x0100
    iManufacturer: int = 1
    iProduct: int = 2
    iSerialNumber: int = 3
    bNumConfigurations: int = 1
    address: int = 1
    bus: int = 1
    port_number: int = 1
    port_numbers: tuple[int, ...] = (1,)
    speed: int = 2  # usb.util.SPEED_FULL

    def to_bytes(self) -> bytes:
        return bytes([self.bLength, self.bDescriptorType]) + self.bcdUSB.to_bytes(2, "little") + bytes(
            [self.bDeviceClass, self.bDeviceSubClass, self.bDeviceProtocol, self.bMaxPacketSize0]
        ) + self.idVendor.to_bytes(2, "little") + self.idProduct.to_bytes(2, "little") + self.bcdDevice.to_bytes(
            2, "little"
        ) + bytes([self.iManufacturer, self.iProduct, self.iSerialNumber, self.bNumConfigurations])


@dataclass
class _ConfigDescriptor:
    bLength: int = 9
    bDescriptorType: int = _DESC_CONFIG
    wTotalLength: int = 9 + 9 + 7 + 7
    bNumInterfaces: int = 1
    bConfigurationValue: int = 1
    iConfiguration: int = 0
    bmAttributes: int = 0x80  # bus powered
    bMaxPower: int = 50  # x 2 mA
    extra_descriptors: list[int] = field(default_factory=list)

    def to_bytes(self) -> bytes:
        return bytes([self.bLength, self.bDescriptorType]) + self.wTotalLength.to_bytes(2, "little") + bytes(
            [self.bNumInterfaces, self.bConfigurationValue, self.iConfiguration, self.bmAttributes, self.bMaxPower]
        )


@dataclass
class _InterfaceDescriptor:
    bLength: int = 9
    bDescriptorType: int = 4
    bInterfaceNumber: int = 0
    bAlternateSetting: int = 0
    bNumEndpoints: int = 2
    bInterfaceClass: int = INTERFACE_CLASS_VENDOR
    bInterfaceSubClass: int = 0x00
    bInterfaceProtocol: int = 0x00
    iInterface: int = 4
    extra_descriptors: list[int] = field(default_factory=list)

    def to_bytes(self) -> bytes:
        return bytes([self.bLength, self.bDescriptorType, self.bInterfaceNumber, self.bAlternateSetting,
                      self.bNumEndpoints, self.bInterfaceClass, self.bInterfaceSubClass, self.bInterfaceProtocol,
                      self.iInterface])


@dataclass
class _EndpointDescriptor:
    bEndpointAddress: int
    bLength: int = 7
    bDescriptorType: int = 5
    bmAttributes: int = 0x02  # bulk
    wMaxPacketSize: int = MAX_PACKET
    bInterval: int = 0
    bRefresh: int = 0
    bSynchAddress: int = 0
    extra_descriptors: list[int] = field(default_factory=list)

    def to_bytes(self) -> bytes:
        return bytes([self.bLength, self.bDescriptorType, self.bEndpointAddress, self.bmAttributes]) + \
            self.wMaxPacketSize.to_bytes(2, "little") + bytes([self.bInterval])


class _Handle:
    """What ``open_device`` returns: one host session on the device."""

    def __init__(self, dev: object) -> None:
        self.dev = dev
        self.open = True
        self.claimed: set[int] = set()


def _usb_error(msg: str, code: int, err: int) -> usb.core.USBError:
    return usb.core.USBError(msg, code, err)


class EmulatedUsbBackend(usb.backend.IBackend):
    """A pyusb backend with one emulated bridge board on it (see module docstring)."""

    def __init__(
        self,
        device: ByteDevice,
        *,
        vid: int = DEFAULT_VID,
        pid: int = DEFAULT_PID,
        serial_number: str = "PHB-EMU-0001",
        manufacturer: str = "piezo-hil",
        product: str = "piezo-hil bridge (emulated)",
    ) -> None:
        super().__init__()
        self.device = device
        self._dev_desc = _DeviceDescriptor(idVendor=vid, idProduct=pid)
        self._cfg_desc = _ConfigDescriptor()
        self._intf_desc = _InterfaceDescriptor()
        self._ep_desc = (_EndpointDescriptor(EP_OUT), _EndpointDescriptor(EP_IN))
        self._strings = {1: manufacturer, 2: product, 3: serial_number, 4: "bridge bulk stream"}
        self._dev_id = object()  # what enumerate_devices yields
        self._lock = threading.RLock()
        self._data_ready = threading.Condition(self._lock)  # a waiting bulk_read wakes on new IN data
        self._in_fifo = bytearray()
        self._configuration = 0
        self._handle: _Handle | None = None
        self._plugged = True
        self._next_poll_s = time.monotonic() + self._interval()
        #: counters a test can look at
        self.sessions = 0
        self.bulk_out_bytes = 0
        self.bulk_in_bytes = 0
        self.dropped_in_bytes = 0

    # --- the cable -------------------------------------------------------------
    def unplug(self) -> None:
        """Pull the cable: the device goes safe and every later call fails with NO_DEVICE."""
        with self._lock:
            if self._plugged:
                self._plugged = False
                self.device.link_lost(time.monotonic())
                self._in_fifo.clear()
                self._data_ready.notify_all()

    def plug(self) -> None:
        """Plug the cable back in (the host must find and open the device again)."""
        with self._lock:
            self._plugged = True
            self._configuration = 0
            self._handle = None

    # --- device side -------------------------------------------------------------
    def _interval(self) -> float:
        dt = float(self.device.poll_interval_s())
        return dt if dt >= 0.0 else 0.0

    def _push(self, data: bytes) -> None:
        if data:
            self._data_ready.notify_all()
            self._in_fifo += data
            if len(self._in_fifo) > _MAX_IN_FIFO:
                drop = len(self._in_fifo) - _MAX_IN_FIFO
                del self._in_fifo[:drop]
                self.dropped_in_bytes += drop

    def _service(self, now_s: float) -> None:
        if now_s >= self._next_poll_s:
            self._push(self.device.poll(now_s))
            self._next_poll_s = now_s + self._interval()

    def _check(self, handle: object | None = None) -> None:
        if not self._plugged:
            raise _usb_error("No such device (it may have been disconnected)", _LIBUSB_ERROR_NO_DEVICE, errno.ENODEV)
        if handle is not None and (handle is not self._handle or not getattr(handle, "open", False)):
            raise _usb_error("Invalid handle (device closed or re-opened)", _LIBUSB_ERROR_NO_DEVICE, errno.ENODEV)

    # --- enumeration and descriptors ---------------------------------------------
    def enumerate_devices(self):  # type: ignore[no-untyped-def]
        if self._plugged:
            yield self._dev_id

    def get_device_descriptor(self, dev: object) -> _DeviceDescriptor:
        return self._dev_desc

    def get_configuration_descriptor(self, dev: object, config: int) -> _ConfigDescriptor:
        if config != 0:
            raise IndexError(f"configuration index {config} out of range (the board has 1)")
        return self._cfg_desc

    def get_interface_descriptor(self, dev: object, intf: int, alt: int, config: int) -> _InterfaceDescriptor:
        if config != 0:
            raise IndexError(f"configuration index {config} out of range")
        if intf != 0:
            raise IndexError(f"interface index {intf} out of range (the board has 1)")
        if alt != 0:
            raise IndexError(f"alternate setting {alt} out of range (the board has 1)")
        return self._intf_desc

    def get_endpoint_descriptor(self, dev: object, ep: int, intf: int, alt: int, config: int) -> _EndpointDescriptor:
        if config != 0 or intf != 0 or alt != 0:
            raise IndexError(f"(config {config}, interface {intf}, alt {alt}) out of range")
        if not 0 <= ep < len(self._ep_desc):
            raise IndexError(f"endpoint index {ep} out of range (the interface has 2)")
        return self._ep_desc[ep]

    def get_parent(self, dev: object) -> None:
        return None

    # --- sessions ------------------------------------------------------------------
    def open_device(self, dev: object) -> _Handle:
        with self._lock:
            self._check()
            if self._handle is not None and self._handle.open:
                raise _usb_error("Resource busy (the device is open in another session)", _LIBUSB_ERROR_BUSY,
                                 errno.EBUSY)
            self._handle = _Handle(dev)
            return self._handle

    def close_device(self, dev_handle: _Handle) -> None:
        with self._lock:
            dev_handle.open = False
            if self._handle is dev_handle:
                self._handle = None

    def set_configuration(self, dev_handle: _Handle, config_value: int) -> None:
        with self._lock:
            self._check(dev_handle)
            if config_value not in (0, self._cfg_desc.bConfigurationValue):
                raise _usb_error(f"Invalid configuration value {config_value}", _LIBUSB_ERROR_INVALID_PARAM,
                                 errno.EINVAL)
            # a new configuration is a new session: the firmware drops what the last host left
            now = time.monotonic()
            self.device.link_lost(now)
            self._in_fifo.clear()
            self._next_poll_s = now + self._interval()
            self._configuration = config_value
            if config_value:
                self.sessions += 1

    def get_configuration(self, dev_handle: _Handle) -> int:
        with self._lock:
            self._check(dev_handle)
            return self._configuration

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int) -> None:
        with self._lock:
            self._check(dev_handle)
            if intf != 0 or altsetting != 0:
                raise _usb_error(f"No interface {intf} alt {altsetting}", _LIBUSB_ERROR_INVALID_PARAM, errno.EINVAL)

    def claim_interface(self, dev_handle: _Handle, intf: int) -> None:
        with self._lock:
            self._check(dev_handle)
            if intf != 0:
                raise _usb_error(f"No interface {intf}", _LIBUSB_ERROR_INVALID_PARAM, errno.EINVAL)
            dev_handle.claimed.add(intf)

    def release_interface(self, dev_handle: _Handle, intf: int) -> None:
        with self._lock:
            dev_handle.claimed.discard(intf)

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int) -> bool:
        return False  # vendor class: no kernel driver binds to it

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        return None

    def attach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        return None

    def clear_halt(self, dev_handle: _Handle, ep: int) -> None:
        self._check(dev_handle)

    def reset_device(self, dev_handle: _Handle) -> None:
        with self._lock:
            self._check(dev_handle)
            self.device.link_lost(time.monotonic())
            self._in_fifo.clear()
            self._configuration = 0

    def _ready_for_io(self, dev_handle: _Handle, ep: int, want: int) -> None:
        self._check(dev_handle)
        if self._configuration == 0:
            raise _usb_error("Device not configured", _LIBUSB_ERROR_IO, errno.EIO)
        if 0 not in dev_handle.claimed:
            raise _usb_error("Interface 0 not claimed", _LIBUSB_ERROR_IO, errno.EIO)
        if ep != want:
            raise _usb_error(f"No bulk endpoint 0x{ep:02x} in that direction", _LIBUSB_ERROR_PIPE, errno.EPIPE)

    # --- bulk endpoints --------------------------------------------------------------
    def bulk_write(self, dev_handle: _Handle, ep: int, intf: int, data: array.array, timeout: int) -> int:
        with self._lock:
            self._ready_for_io(dev_handle, ep, EP_OUT)
            payload = bytes(data)
            now = time.monotonic()
            self._service(now)
            self._push(self.device.receive(payload, now))
            self._next_poll_s = now + self._interval()
            self.bulk_out_bytes += len(payload)
            return len(payload)

    def bulk_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array.array, timeout: int) -> int:
        # timeout in ms; 0 means "no time limit" in libusb
        deadline = math.inf if timeout == 0 else time.monotonic() + timeout / 1000.0
        size = len(buff) * buff.itemsize
        with self._lock:
            while True:
                self._ready_for_io(dev_handle, ep, EP_IN)
                now = time.monotonic()
                self._service(now)
                if self._in_fifo:
                    n = min(size, len(self._in_fifo))
                    memoryview(buff).cast("B")[:n] = self._in_fifo[:n]
                    del self._in_fifo[:n]
                    self.bulk_in_bytes += n
                    return n
                if now >= deadline:
                    raise usb.core.USBTimeoutError("Operation timed out", _LIBUSB_ERROR_TIMEOUT, errno.ETIMEDOUT)
                wake = min(deadline, self._next_poll_s)
                # sleep until the device's next poll, the deadline, or new data from bulk_write
                self._data_ready.wait(None if math.isinf(wake) else max(0.0, wake - now))

    def intr_write(self, dev_handle: _Handle, ep: int, intf: int, data: array.array, timeout: int) -> int:
        raise _usb_error("The board has no interrupt endpoints", _LIBUSB_ERROR_PIPE, errno.EPIPE)

    def intr_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array.array, timeout: int) -> int:
        raise _usb_error("The board has no interrupt endpoints", _LIBUSB_ERROR_PIPE, errno.EPIPE)

    # --- endpoint 0 ----------------------------------------------------------------------
    def _descriptor_bytes(self, dtype: int, index: int, langid: int) -> bytes:
        if dtype == _DESC_DEVICE and index == 0:
            return self._dev_desc.to_bytes()
        if dtype == _DESC_CONFIG and index == 0:
            return (self._cfg_desc.to_bytes() + self._intf_desc.to_bytes()
                    + b"".join(e.to_bytes() for e in self._ep_desc))
        if dtype == _DESC_STRING:
            if index == 0:
                return bytes([4, _DESC_STRING]) + (0x0409).to_bytes(2, "little")
            text = self._strings.get(index)
            if text is not None:
                body = text.encode("utf-16-le")
                return bytes([2 + len(body), _DESC_STRING]) + body
        raise _usb_error(f"Pipe error (no descriptor type {dtype} index {index})", _LIBUSB_ERROR_PIPE, errno.EPIPE)

    def ctrl_transfer(self, dev_handle: _Handle, bmRequestType: int, bRequest: int, wValue: int, wIndex: int,
                      data: array.array, timeout: int) -> int:
        with self._lock:
            self._check(dev_handle)
            device_to_host = bool(bmRequestType & 0x80)
            rtype = (bmRequestType >> 5) & 0x3
            if rtype == 0 and device_to_host:  # standard IN request
                if bRequest == _GET_DESCRIPTOR:
                    reply = self._descriptor_bytes(wValue >> 8, wValue & 0xFF, wIndex)
                elif bRequest == _GET_STATUS:
                    reply = b"\x00\x00"
                elif bRequest == _GET_CONFIGURATION:
                    reply = bytes([self._configuration])
                else:
                    raise _usb_error(f"Pipe error (request 0x{bRequest:02x} not supported)", _LIBUSB_ERROR_PIPE,
                                     errno.EPIPE)
                n = min(len(reply), len(data) * data.itemsize)
                memoryview(data).cast("B")[:n] = reply[:n]
                return n
            raise _usb_error(f"Pipe error (control request type 0x{bmRequestType:02x} request 0x{bRequest:02x} "
                             "not supported)", _LIBUSB_ERROR_PIPE, errno.EPIPE)
