"""Identification of the Dahl model from the stage's major loop (thesis §2.2.3, §2.4).

    res = identify(bridge)                          # init, then -2 → 7 → -2 V at 0.1 V/s; fit; report
    res = identify(bridge, save_to="stage.dahl.json")
    res = identify_from_file("loop.csv", t_col="t", u_col="u", y_col="y")

The loop comes either from the stage (after a full-loop initialisation, in the
same armed session so nothing disturbs the state in between) or from a recorded
file. The fit (`piezo_hil.identification.hysteresis`) reports its quality and
the hysteresis before/after compensation in % of range; the model is saved as a
versioned file that later runs load with `piezo_hil.models.dahl.load_model`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from piezo_hil.errors import ConfigError
from piezo_hil.hal import Bridge
from piezo_hil.identification.hysteresis import FitResult, OuterLoop, fit_outer_loop, load_loop_csv, outer_loop
from piezo_hil.models.dahl import save_model

from ._recorder import recorder
from ._session import OpenLoopSession, Progress, through
from .initialise import InitConfig, InitResult, run_initialisation


@dataclass(frozen=True)
class IdentifyConfig:
    """The pseudo-static major loop (V, V/s) and the fit."""

    bottom_v: float = -2.0
    top_v: float = 7.0
    rate_v_per_s: float = 0.1
    method: str = "varpro"          # or "derivative" (eq. 2.13-2.14)
    order: int = 4
    init: InitConfig = field(default_factory=InitConfig)

    def __post_init__(self) -> None:
        if not self.init.bottom_v <= self.bottom_v < self.top_v <= self.init.top_v:
            raise ConfigError(f"IdentifyConfig: the major loop {self.bottom_v}..{self.top_v} V must lie inside "
                              f"the initialisation range {self.init.bottom_v}..{self.init.top_v} V")
        if self.method not in ("varpro", "derivative"):
            raise ConfigError(f"IdentifyConfig.method={self.method!r}: choose 'varpro' or 'derivative'")
        if not 1 <= self.order <= 12:
            raise ConfigError(f"IdentifyConfig.order={self.order!r}: must be 1..12")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class IdentifyResult:
    fit: FitResult
    loop: OuterLoop
    init: InitResult | None = None
    model_path: Path | None = None
    true_loop_um: Any = None        # the twin's noise-free output along the loop, if reported

    def meta(self) -> dict[str, Any]:
        return {"fit": self.fit.to_dict(), "source": self.loop.source,
                "range_um": self.loop.range_um}


def measure_major_loop(bridge: Bridge, config: IdentifyConfig = IdentifyConfig(), *, rec: Any = None,
                       progress: Progress | None = None) -> tuple[OuterLoop, InitResult, Any]:
    """Initialise, then play bottom → top → bottom at the rate; returns the validated loop."""
    c = config
    with OpenLoopSession(bridge, rate_hz=c.init.sample_rate_hz, u_min_v=c.init.bottom_v, u_max_v=c.init.top_v,
                         hold_v=c.init.bottom_v, rec=rec, progress=progress) as s:
        init = run_initialisation(s, c.init)
        if c.bottom_v != c.init.bottom_v:
            s.play(through([c.bottom_v], s.last_u_v, c.rate_v_per_s, s.rate_hz), "to the loop's bottom")
        u = through([c.top_v, c.bottom_v], c.bottom_v, c.rate_v_per_s, s.rate_hz)
        start = s.hold(1.0 / s.rate_hz, "loop start")            # the sample at the bottom reversal
        p = s.play(u, "major loop")
        if c.bottom_v != c.init.bottom_v:
            s.play(through([c.init.bottom_v], s.last_u_v, c.rate_v_per_s, s.rate_hz), "back to the hold")
    t = np.concatenate([start.t_s, p.t_s])
    uu = np.concatenate([start.u_v, p.u_v])
    yy = np.concatenate([start.y_um, p.y_um])
    truth = None if p.true_um is None or start.true_um is None else np.concatenate([start.true_um, p.true_um])
    return outer_loop(t, uu, yy, source=f"{bridge.info.url} major loop {c.bottom_v:g}..{c.top_v:g} V "
                                        f"at {c.rate_v_per_s:g} V/s"), init, truth


def identify(bridge: Bridge, config: IdentifyConfig = IdentifyConfig(), *, save_to: str | Path | None = None,
             rec: Any = None, progress: Progress | None = None) -> IdentifyResult:
    """Run the major loop on the stage after initialisation, fit, report, optionally save."""
    loop, init, truth = measure_major_loop(bridge, config, rec=rec, progress=progress)
    res = _fit_and_save(loop, config.method, config.order, save_to, rec)
    res.init = init
    res.true_loop_um = truth
    return res


def identify_from_file(path: str | Path, *, t_col: str = "t_s", u_col: str = "u_v", y_col: str = "y_um",
                       y_scale: float = 1.0, u_scale: float = 1.0, method: str = "varpro", order: int = 4,
                       save_to: str | Path | None = None, rec: Any = None) -> IdentifyResult:
    """Fit a loop recorded in a CSV file (named columns; scales convert to µm and V)."""
    loop = load_loop_csv(path, t_col=t_col, u_col=u_col, y_col=y_col, y_scale=y_scale, u_scale=u_scale)
    return _fit_and_save(loop, method, order, save_to, rec)


def identify_from_arrays(t_s: Any, u_v: Any, y_um: Any, *, method: str = "varpro", order: int = 4,
                         save_to: str | Path | None = None, source: str = "arrays") -> IdentifyResult:
    return _fit_and_save(outer_loop(t_s, u_v, y_um, source=source), method, order, save_to, None)


def _fit_and_save(loop: OuterLoop, method: str, order: int, save_to: str | Path | None, rec: Any) -> IdentifyResult:
    fit = fit_outer_loop(loop, method=method, order=order)
    res = IdentifyResult(fit=fit, loop=loop)
    recorder(rec).event("fit", fit.summary(), **{k: v for k, v in fit.to_dict().items() if k != "extra"})
    if save_to is not None:
        res.model_path = save_model(save_to, fit.params, meta=res.meta())
    return res
