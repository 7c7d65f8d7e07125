"""Full-loop initialisation (thesis §2.2.3, §3.2.1).

The stage is driven over the whole allowed input range and back — bottom → top →
bottom at a low rate (default 0.1 V/s) — and held at the bottom, so that every
minor loop of its past is wiped out and it sits on a known outer loop. The
thesis ramps 0 → +10 V → -2 V and starts its experiments from -2 V.

Afterwards the stage's hysteresis state is "known" and a Dahl model given to
`initialise` is reset to match (`DahlModel.reset_initialised` at the measured
bottom position). Without it the state is "unknown": `DahlModel` then warns
whenever it is used (`UnknownStateWarning`).

On the twin (lockstep, virtual time) the default 250 s of stage time takes a
couple of seconds; on a bench it takes the stage time, and `progress` reports it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from piezo_hil.errors import ConfigError
from piezo_hil.hal import Bridge
from piezo_hil.models.dahl import DahlModel, HysteresisState

from ._session import OpenLoopSession, Played, Progress, ramp


@dataclass(frozen=True)
class InitConfig:
    """bottom_v/top_v: the allowed input range (V); rate in V/s; hold at the bottom (s)."""

    bottom_v: float = -2.0
    top_v: float = 10.0
    rate_v_per_s: float = 0.1
    hold_s: float = 10.0
    sample_rate_hz: int = 1000

    def __post_init__(self) -> None:
        if not self.bottom_v < self.top_v:
            raise ConfigError(f"InitConfig: bottom_v={self.bottom_v} must be below top_v={self.top_v}")
        if not self.rate_v_per_s > 0:
            raise ConfigError(f"InitConfig: rate_v_per_s={self.rate_v_per_s!r} must be > 0")
        if not self.hold_s >= 0:
            raise ConfigError(f"InitConfig: hold_s={self.hold_s!r} must be >= 0")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class InitResult:
    """The recorded initialisation and the state it leaves."""

    config: InitConfig
    played: Played
    y_bottom_um: float          # mean over the last 0.1 s of the hold
    y_top_um: float             # highest measured output (the sensor may saturate)
    saturated_samples: int
    state: HysteresisState = HysteresisState.KNOWN

    @property
    def duration_s(self) -> float:
        return len(self.played) / self.config.sample_rate_hz


def initialisation_waveform(c: InitConfig, start_v: float | None = None) -> np.ndarray:
    """start (default bottom) → top → bottom at the rate, then the hold; sampled at c.sample_rate_hz."""
    a = c.bottom_v if start_v is None else start_v
    fs = c.sample_rate_hz
    parts = [ramp(a, c.top_v, c.rate_v_per_s, fs), ramp(c.top_v, c.bottom_v, c.rate_v_per_s, fs)]
    if c.hold_s > 0:
        parts.append(np.full(int(round(c.hold_s * fs)), c.bottom_v))
    return np.concatenate(parts)


def run_initialisation(session: OpenLoopSession, c: InitConfig, model: DahlModel | None = None) -> InitResult:
    """Play the initialisation inside an open session (which must allow bottom_v..top_v)."""
    u = initialisation_waveform(c, start_v=session.last_u_v)
    played = session.play(u, "full-loop initialisation")
    tail = max(1, c.sample_rate_hz // 10)
    y_bottom = float(np.mean(played.y_um[-tail:]))
    res = InitResult(config=c, played=played, y_bottom_um=y_bottom, y_top_um=float(np.max(played.y_um)),
                     saturated_samples=played.saturated)
    if model is not None:
        model.reset_initialised(y_bottom)
    session.rec.event("state", "hysteresis state known (full-loop initialisation)", y_bottom_um=y_bottom,
                      saturated_samples=played.saturated)
    return res


def initialise(bridge: Bridge, config: InitConfig = InitConfig(), *, model: DahlModel | None = None,
               rec: Any = None, progress: Progress | None = None) -> InitResult:
    """Full-loop initialisation through the Bridge; leaves it disarmed holding bottom_v.

    The bridge's safe output is bottom_v, so disarming after the hold does not move the stage.
    """
    with OpenLoopSession(bridge, rate_hz=config.sample_rate_hz, u_min_v=config.bottom_v, u_max_v=config.top_v,
                         hold_v=config.bottom_v, rec=rec, progress=progress) as s:
        return run_initialisation(s, config, model)
