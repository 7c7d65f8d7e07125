"""The URL registry: scheme → "module:callable", imported only when a URL needs it.

Each opener takes ``(url, **options)`` and returns a :class:`~piezo_hil.hal.base.Bridge`.
"""

from __future__ import annotations

import importlib
from typing import Any, Callable
from urllib.parse import urlsplit

from piezo_hil.errors import ConfigError

BACKENDS: dict[str, str] = {
    "twin": "piezo_hil.hal.twin:open_twin",
    "twin+framed": "piezo_hil.hal.twin:open_twin_framed",
    "serial": "piezo_hil.hal.remote:open_serial_bridge",
    "socket": "piezo_hil.hal.remote:open_serial_bridge",
    "loop": "piezo_hil.hal.remote:open_serial_bridge",
    "usb": "piezo_hil.hal.remote:open_usb_bridge",
}


def register_backend(scheme: str, target: str) -> None:
    """Add or replace a backend: ``target`` is "module:callable"."""
    if ":" not in target:
        raise ConfigError(f"backend target {target!r} must look like 'package.module:callable'")
    BACKENDS[scheme.lower()] = target


def resolve(scheme: str) -> Callable[..., Any]:
    target = BACKENDS.get(scheme.lower())
    if target is None:
        raise ConfigError(f"unknown bridge URL scheme {scheme!r}; known: {', '.join(sorted(BACKENDS))}")
    mod, _, name = target.partition(":")
    return getattr(importlib.import_module(mod), name)


def open_bridge(url: str = "twin://", **options: Any) -> Any:
    """Open the bridge named by ``url`` (twin://, twin+framed://, serial://, socket://, usb://).

    A bare device path (``/dev/ttyACM0``, ``COM3``) is treated as ``serial://``.
    """
    scheme = urlsplit(url).scheme if "://" in url else "serial"
    return resolve(scheme)(url, **options)
