"""Bridges over real byte links: serial:// and socket:// (pyserial), usb:// (pyusb).

The transports themselves live in ``piezo_hil.hal.transports``; this module only puts a
:class:`FramedLink` on top of them. Option ``timeout`` (s) in the URL query or as a keyword.
"""

from __future__ import annotations

from typing import Any
from urllib.parse import parse_qs, urlsplit

from piezo_hil.errors import ConfigError

from .base import Bridge
from .framed import FramedLink


def _timeout(url: str, options: dict[str, Any]) -> float:
    if "timeout" in options:
        return float(options.pop("timeout"))
    q = parse_qs(urlsplit(url).query)
    try:
        return float(q.get("timeout", ["1.0"])[-1])
    except ValueError:
        raise ConfigError(f"{url}: timeout={q['timeout'][-1]!r} is not a number") from None


def open_serial_bridge(url: str, **options: Any) -> Bridge:
    from piezo_hil.hal.transports.serial import open_serial
    timeout = _timeout(url, options)
    return Bridge(FramedLink(open_serial(url, **options), timeout_s=timeout), url)


def open_usb_bridge(url: str, **options: Any) -> Bridge:
    from piezo_hil.hal.transports.usb import open_usb
    timeout = _timeout(url, options)
    return Bridge(FramedLink(open_usb(url, **options), timeout_s=timeout), url)
