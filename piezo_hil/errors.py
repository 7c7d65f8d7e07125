"""Typed exceptions of piezo-hil, one family per phase.

Every error names what was wrong (the key, the field, the frame, the limit) so
that a user on a bench can act on it without reading a traceback.
"""

from __future__ import annotations


class PiezoHilError(Exception):
    """Base class of every error raised by piezo-hil."""


# --- talking to the bridge -------------------------------------------------
class BridgeError(PiezoHilError):
    """Base class of errors that come from the bridge or the link to it."""


class BridgeConnectionError(BridgeError):
    """The link could not be opened, or was lost (port gone, device unplugged, peer died)."""


class ProtocolError(BridgeError):
    """A frame or message broke the wire protocol (bad CRC, bad length, unknown type, bad version)."""


class BridgeTimeoutError(BridgeError):
    """The bridge did not answer within the allowed time."""


class FaultError(BridgeError):
    """The bridge reported a fault (watchdog, deadline misses, limit, saturation) and went safe.

    ``code`` is the protocol's numeric fault code, ``name`` its symbolic name.
    """

    def __init__(self, message: str, code: int = 0, name: str = "") -> None:
        super().__init__(message)
        self.code = code
        self.name = name


class LifecycleError(BridgeError):
    """A command was issued out of lifecycle order (for example, output before arm)."""


# --- data the user gives us -------------------------------------------------
class ConfigError(PiezoHilError, ValueError):
    """A configuration file or value is invalid; the message names the key and the allowed values."""


class DataError(PiezoHilError, ValueError):
    """Recorded or supplied data cannot be used (too short, NaNs, no reversal, wrong units)."""


class TrajectoryError(PiezoHilError, ValueError):
    """A trajectory is refused before anything moves (beyond range, too fast)."""
