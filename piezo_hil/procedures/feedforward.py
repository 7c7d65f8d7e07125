"""Open-loop feedforward compensation of hysteresis (thesis §2.6, figures 2.14 and 2.15).

The model runs from the desired output: u = y_d/k + u_h(y_d) — no inverse is
needed, since the extended Dahl model maps displacement to input. A 10 µm
triangle is tracked at 0.2, 2 and 40 µm/s, with and without a full-loop
initialisation before it. Reported: the largest tracking error, the error
after the first ascending ramp, and the straight line fitted to y against y_d
(slope, offset in the loop's coordinates, largest residual).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from piezo_hil.errors import ConfigError
from piezo_hil.hal import Bridge
from piezo_hil.models.dahl import DahlModel, DahlParams, UnknownStateWarning

from ._session import OpenLoopSession, Progress, through
from .initialise import InitConfig, run_initialisation


@dataclass(frozen=True)
class FeedforwardConfig:
    span_um: float = 10.0
    speeds_um_s: tuple[float, ...] = (0.2, 2.0, 40.0)
    ramps: int = 4                        # up, down, up, down
    start_um: float | None = None         # bottom of the triangle; default the position where it starts
    unknown_start_v: float = 0.0          # without initialisation: the input the run starts from
    init: InitConfig = field(default_factory=InitConfig)

    def __post_init__(self) -> None:
        if not self.span_um > 0:
            raise ConfigError(f"FeedforwardConfig.span_um={self.span_um!r} must be > 0")
        if not self.speeds_um_s or not all(v > 0 for v in self.speeds_um_s):
            raise ConfigError(f"FeedforwardConfig.speeds_um_s={self.speeds_um_s!r}: speeds must be > 0")
        if self.ramps < 2:
            raise ConfigError(f"FeedforwardConfig.ramps={self.ramps!r}: need at least 2 (up and down)")


@dataclass
class FeedforwardResult:
    speed_um_s: float
    initialised: bool
    t_s: np.ndarray
    y_d_um: np.ndarray
    u_v: np.ndarray
    y_um: np.ndarray
    true_um: np.ndarray | None
    origin_um: float                      # the loop origin: fits are in y - origin coordinates
    max_error_um: float                   # max |y - y_d| over the run
    max_error_after_first_um: float       # ... after the first ascending ramp
    slope: float                          # y = slope·y_d + offset (loop coordinates), after the first ramp
    offset_um: float
    fit_residual_um: float                # largest |y - line| after the first ramp
    clamped_samples: int = 0
    figure: Path | None = None

    def summary(self) -> str:
        init = "initialised" if self.initialised else "no init    "
        return (f"{self.speed_um_s:6.3g} µm/s {init}: max |e| {self.max_error_um:.3f} µm "
                f"(after 1st ramp {self.max_error_after_first_um:.3f}); y = {self.slope:.3f}·y_d "
                f"{self.offset_um:+.3f} µm, residual {self.fit_residual_um:.3f} µm")

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("speed_um_s", "initialised", "origin_um", "max_error_um",
                                              "max_error_after_first_um", "slope", "offset_um",
                                              "fit_residual_um", "clamped_samples")}


def triangle_um(start_um: float, span_um: float, speed_um_s: float, ramps: int, rate_hz: int) -> np.ndarray:
    """start → start+span → start … (ramps legs) at speed, sampled at rate_hz (first sample excluded)."""
    levels = [start_um + (span_um if i % 2 == 0 else 0.0) for i in range(ramps)]
    return through(levels, start_um, speed_um_s, rate_hz)


def run_feedforward(bridge: Bridge, params: DahlParams, speed_um_s: float, *, initialise: bool = True,
                    config: FeedforwardConfig = FeedforwardConfig(), out_dir: str | Path | None = None,
                    rec: Any = None, progress: Progress | None = None) -> FeedforwardResult:
    """Track the triangle open loop by u = y_d/k + u_h(y_d) through the Bridge."""
    c = config
    ic = c.init
    rate = ic.sample_rate_hz
    hold = ic.bottom_v if initialise else c.unknown_start_v
    model = DahlModel(params)
    with OpenLoopSession(bridge, rate_hz=rate, u_min_v=ic.bottom_v, u_max_v=ic.top_v, hold_v=hold, rec=rec,
                         progress=progress) as s:
        if initialise:
            init = run_initialisation(s, ic, model)
            y_start = init.y_bottom_um
        else:
            if s.last_u_v != hold:
                s.play(through([hold], s.last_u_v, ic.rate_v_per_s, rate), "to the start")
            y_start = float(np.mean(s.hold(0.1, "start").y_um))
            model.reset_unknown(y_start)
        y0 = y_start if c.start_um is None else c.start_um
        yd = np.concatenate([[y0], triangle_um(y0, c.span_um, speed_um_s, c.ramps, rate)])
        with warnings.catch_warnings():
            if not initialise:
                warnings.simplefilter("ignore", UnknownStateWarning)   # the run measures exactly that
            u = model.feedforward_trajectory_v(yd)
        clamped = int(np.count_nonzero((u < ic.bottom_v) | (u > ic.top_v)))
        u = np.clip(u, ic.bottom_v, ic.top_v)
        if s.last_u_v != u[0]:
            s.play(through([float(u[0])], s.last_u_v, ic.rate_v_per_s, rate), "to the first input")
        p = s.play(u, f"feedforward {speed_um_s:g} µm/s")
        if s.last_u_v != hold:
            s.play(through([hold], s.last_u_v, ic.rate_v_per_s, rate), "back to the hold")
    res = _metrics(speed_um_s, initialise, p.t_s - p.t_s[0], yd, u, p.y_um, p.true_um,
                   params.y0 if initialise else y0, c.span_um, clamped)
    if out_dir is not None:
        res.figure = save_figure(res, Path(out_dir) / f"feedforward-{speed_um_s:g}um_s-"
                                                      f"{'init' if initialise else 'noinit'}.png")
    return res


def _metrics(speed: float, initialised: bool, t: np.ndarray, yd: np.ndarray, u: np.ndarray, y: np.ndarray,
             truth: np.ndarray | None, origin: float, span: float, clamped: int) -> FeedforwardResult:
    e = y - yd
    first = int(np.argmax(yd))                  # end of the first ascending ramp
    after = slice(first, None)
    a, b = np.polyfit(yd[after] - origin, y[after] - origin, 1)
    resid = (y[after] - origin) - (a * (yd[after] - origin) + b)
    return FeedforwardResult(
        speed_um_s=speed, initialised=initialised, t_s=t, y_d_um=yd, u_v=u, y_um=y, true_um=truth,
        origin_um=origin, max_error_um=float(np.max(np.abs(e))),
        max_error_after_first_um=float(np.max(np.abs(e[after]))), slope=float(a), offset_um=float(b),
        fit_residual_um=float(np.max(np.abs(resid))), clamped_samples=clamped)


def feedforward(bridge: Bridge, params: DahlParams, config: FeedforwardConfig = FeedforwardConfig(), *,
                with_init: tuple[bool, ...] = (True, False), out_dir: str | Path | None = None, rec: Any = None,
                progress: Progress | None = None) -> list[FeedforwardResult]:
    """Every speed, with and (after the initialised runs) without initialisation."""
    out = []
    for init in with_init:
        for v in config.speeds_um_s:
            out.append(run_feedforward(bridge, params, v, initialise=init, config=config, out_dir=out_dir,
                                       rec=rec, progress=progress))
    return out


def save_figure(res: FeedforwardResult, path: Path) -> Path:
    """Figure 2.14-style pair: output against input, and output against reference."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    ax[0].plot(res.u_v, res.y_um, lw=0.7)
    ax[0].set(xlabel="u (V)", ylabel="y (µm)", title="output vs input")
    ax[1].plot(res.y_d_um, res.y_um, lw=0.7)
    ax[1].plot(res.y_d_um, res.y_d_um, "k--", lw=0.5)
    ax[1].set(xlabel="y_d (µm)", ylabel="y (µm)",
              title=f"y = {res.slope:.3f} y_d {res.offset_um:+.3f} (loop coords)")
    ax[2].plot(res.t_s, res.y_um - res.y_d_um, lw=0.7)
    ax[2].set(xlabel="time (s)", ylabel="e = y - y_d (µm)", title=f"max |e| {res.max_error_um:.3f} µm")
    for a_ in ax:
        a_.grid(True, lw=0.3)
    fig.suptitle(f"open-loop feedforward, 10 µm triangle at {res.speed_um_s:g} µm/s, "
                 f"{'after' if res.initialised else 'without'} initialisation")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
