"""``twin://``: the emulated bridge in this process, the embedded default and the fastest backend.

The host calls the firmware state machine directly (no byte framing), so every safety rule
of the firmware still applies. ``twin+framed://`` puts the same device behind the real
framing through an in-process loop transport.

URL: ``twin://[TWIN]?seed=N&twin=NAME&realtime=0|1&timeout=S`` (TWIN or ``twin=`` names a
bundled twin, default ``p753_e501``).
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence
from urllib.parse import parse_qs, urlsplit

import numpy as np

from piezo_hil.errors import ConfigError
from piezo_hil.protocol.framing import PROTOCOL_VERSION
from piezo_hil.protocol.messages import DeviceInfo, Status, WireConfig

from .base import BlockReplyArrays, Bridge, device_error


def twin_options(url: str) -> dict[str, Any]:
    """Parse the twin options of a ``twin://`` URL (ConfigError names a bad key or value)."""
    parts = urlsplit(url)
    q = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
    allowed = {"seed", "twin", "realtime", "timeout"}
    bad = sorted(set(q) - allowed)
    if bad:
        raise ConfigError(f"{url}: unknown option(s) {', '.join(bad)}; allowed: {', '.join(sorted(allowed))}")
    opts: dict[str, Any] = {"twin": q.get("twin") or parts.netloc or "p753_e501"}
    try:
        opts["seed"] = int(q.get("seed", "0"))
    except ValueError:
        raise ConfigError(f"{url}: seed={q['seed']!r} is not an integer") from None
    rt = q.get("realtime", "0").lower()
    if rt not in ("0", "1", "false", "true", "no", "yes"):
        raise ConfigError(f"{url}: realtime={rt!r}: use 0 or 1")
    opts["realtime"] = rt in ("1", "true", "yes")
    try:
        opts["timeout"] = float(q.get("timeout", "1.0"))
    except ValueError:
        raise ConfigError(f"{url}: timeout={q['timeout']!r} is not a number") from None
    return opts


class DirectLink:
    """Calls the firmware core directly; DeviceError becomes the same host exception a frame would."""

    def __init__(self, device: Any, clock: Callable[[], float] = time.monotonic) -> None:
        from firmware_sim.firmware.core import DeviceError
        self.clock = clock                 # the device's wall clock (tests may pass a fake one)
        self.device = device
        self.core = device.core
        self._DeviceError = DeviceError
        self._wd_s = 0.0

    def _err(self, e: Any, what: str) -> Exception:
        c = self.core
        return device_error(int(e.code), what, int(c.state), int(c.fault), e.detail, str(e))

    def _call(self, what: str, fn: Any, *args: Any) -> Any:
        now = self.clock()
        c = self.core
        try:
            c.touch(now)
            return fn(*args, now)
        except self._DeviceError as e:
            raise self._err(e, what) from None
        finally:
            if c.outbox:
                c.outbox.clear()

    def hello(self) -> DeviceInfo:
        return self._call("handshake", self.core.hello, PROTOCOL_VERSION)

    def configure(self, c: WireConfig) -> WireConfig:
        applied = self._call("configure", self.core.configure, c)
        self._wd_s = applied.watchdog_us * 1e-6
        return applied

    def arm(self) -> int:
        return int(self._call("arm", self.core.arm))

    def disarm(self) -> int:
        return int(self._call("disarm", self.core.disarm))

    def clear_fault(self) -> int:
        return int(self._call("clear_fault", self.core.clear_fault))

    def servo_end(self) -> int:
        return int(self._call("servo_end", self.core.servo_end))

    def status(self) -> Status:
        self.core.touch(self.clock())
        return self.core.status()

    def stream_blocks(self, blocks: Sequence[np.ndarray], truth: bool) -> list[BlockReplyArrays]:
        out = []
        last = len(blocks) - 1
        for i, b in enumerate(blocks):
            r = self._call("stream", self.core.stream, 0, i, b, 1 if i == last else 0)
            out.append(BlockReplyArrays(r.first_tick, r.fifo_level, r.adc, r.flags, r.truth))
        return out

    def servo_begin(self) -> tuple[int, int, int, int, float]:
        return self._call("servo_begin", self.core.servo_begin)

    def servo_out(self, tick: int, code: int) -> tuple[int, int, int, int, float]:
        c = self.core
        now = self.clock()
        if now - c.last_rx_s > self._wd_s:
            c.check_watchdog(now)          # expired: faults, and servo_out then refuses
        c.last_rx_s = now                  # feeds the watchdog, as a valid frame would
        try:
            s = c.servo_out(tick, code, now)
        except self._DeviceError as e:
            raise self._err(e, "servo_step") from None
        if c.outbox:
            c.outbox.clear()
        return s

    def true_position_um(self) -> float | None:
        tw = self.core.twin
        return None if tw is None else float(tw.true_position_um)

    def close(self) -> None:
        self.device.link_lost(self.clock())


def open_twin(url: str = "twin://", **overrides: Any) -> Bridge:
    """``twin://`` — in process, lockstep, no framing."""
    from firmware_sim.firmware import make_device
    o = twin_options(url) | overrides
    if o["realtime"]:
        raise ConfigError(f"{url}: twin:// is lockstep only; use twin+framed://?realtime=1 for real-time pacing")
    dev = make_device(twin=o["twin"], seed=o["seed"], realtime=False)
    return Bridge(DirectLink(dev), url)


def open_twin_framed(url: str = "twin+framed://", **overrides: Any) -> Bridge:
    """``twin+framed://`` — the same device behind full COBS/CRC framing, in process."""
    from firmware_sim.firmware import make_device

    from .framed import FramedLink
    from .loop import LoopTransport
    o = twin_options(url) | overrides
    dev = make_device(twin=o["twin"], seed=o["seed"], realtime=o["realtime"])
    link = FramedLink(LoopTransport(dev), timeout_s=o["timeout"])
    return Bridge(link, url)
