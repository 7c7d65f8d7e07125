"""Validation of the identified model on the stage (thesis §2.5, figures 2.9–2.13).

Each experiment is a sequence of input reversal levels played at a pseudo-static
rate (default 0.1 V/s), after a full-loop initialisation unless it tests
unmatched initial conditions. The model is driven by the measured displacement
and its predicted hysteretic input u_h(y) is subtracted from the input:

    before   y against u            (hysteresis of the stage)
    after    y against u - u_h(y)   (what compensation leaves)

The residual hysteresis is the largest spread of y between branches at the same
(compensated) input, in µm and in % of the range; the linearity residual is the
largest deviation of y from a straight line in u - u_h(y). Each experiment saves
a four-panel figure like figure 2.9: (a) input, (b) output, (c) before, (d) after.

Experiments (levels in V, the default major loop -2..7 V):
    first-order-ascending    reversals from the ascending branch (fig 2.9)
    first-order-descending   reversals from the descending branch (fig 2.10)
    decreasing-amplitude     alternating with decreasing amplitude to an 8th-order reversal (fig 2.11)
    minor-loops              three minor loops on each side of the major loop, wiped out (fig 2.12)
    unmatched                the decreasing-amplitude sequence from 0 V without initialisation, after a
                             history the model is not told of (fig 2.13)
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from piezo_hil.errors import ConfigError
from piezo_hil.hal import Bridge
from piezo_hil.identification.hysteresis import hysteresis_width_um, linearity_residual_um
from piezo_hil.models.dahl import DahlModel, DahlParams, UnknownStateWarning

from ._session import OpenLoopSession, Played, Progress, through
from .initialise import InitConfig, run_initialisation


@dataclass(frozen=True)
class Experiment:
    name: str
    levels_v: tuple[float, ...]          # reversal levels in order, from the start input
    initialise: bool = True
    start_v: float = -2.0                # where the experiment starts (after init: the bottom)
    history_v: tuple[float, ...] = ()    # played before, not told to the model (unknown past)
    title: str = ""


def experiments(bottom_v: float = -2.0, top_v: float = 7.0) -> dict[str, Experiment]:
    """The §2.5 experiments scaled to the major loop bottom_v..top_v (the thesis's -2..7 V)."""
    span = top_v - bottom_v

    def at(f: float) -> float:
        return round(bottom_v + f * span, 6)

    dec = (1.0, 1 / 9, 8 / 9, 2 / 9, 7 / 9, 3 / 9, 6 / 9, 4 / 9, 5 / 9, 0.0)   # 7,-1,6,0,5,1,4,2,3,-2 V
    return {
        "first-order-ascending": Experiment(
            "first-order-ascending", tuple(at(f) for f in (1 / 3, 0, 5 / 9, 0, 7 / 9, 0, 1, 0)),
            title="1st-order reversals from the ascending branch (fig. 2.9)"),
        "first-order-descending": Experiment(
            "first-order-descending", tuple(at(f) for f in (1, 7 / 9, 1, 5 / 9, 1, 3 / 9, 1, 0)),
            title="1st-order reversals from the descending branch (fig. 2.10)"),
        "decreasing-amplitude": Experiment(
            "decreasing-amplitude", tuple(at(f) for f in dec),
            title="reversals with decreasing amplitude, to 8th order (fig. 2.11)"),
        "minor-loops": Experiment(
            "minor-loops", tuple(at(f) for f in (3 / 9, 2 / 9, 4.5 / 9, 3.5 / 9, 6 / 9, 5 / 9, 1, 7 / 9,
                                                 8 / 9, 5.5 / 9, 6.5 / 9, 3 / 9, 4 / 9, 0)),
            title="three minor loops on each side of the major loop (fig. 2.12)"),
        "unmatched": Experiment(
            "unmatched", tuple(at(f) for f in dec), initialise=False, start_v=at(2 / 9),
            history_v=(at(0.75), at(0.15), at(0.55), at(2 / 9)),
            title="unmatched initial conditions: no initialisation (fig. 2.13)"),
    }


@dataclass(frozen=True)
class ValidationConfig:
    rate_v_per_s: float = 0.1
    bottom_v: float = -2.0
    top_v: float = 7.0
    init: InitConfig = field(default_factory=InitConfig)
    range_um: float | None = None        # "% of range" denominator; default: the experiment's span of y

    def __post_init__(self) -> None:
        if not self.init.bottom_v <= self.bottom_v < self.top_v <= self.init.top_v:
            raise ConfigError(f"ValidationConfig: {self.bottom_v}..{self.top_v} V must lie inside the "
                              f"initialisation range {self.init.bottom_v}..{self.init.top_v} V")


@dataclass
class ValidationResult:
    name: str
    title: str
    t_s: np.ndarray
    u_v: np.ndarray
    y_um: np.ndarray
    true_um: np.ndarray | None
    u_h_v: np.ndarray                  # the model's predicted hysteretic input along the run
    range_um: float
    before_um: float                   # hysteresis of y against u
    after_um: float                    # hysteresis of y against u - u_h(y)
    linearity_um: float                # max deviation of y from a line in u - u_h(y)
    initialised: bool
    figure: Path | None = None

    @property
    def compensated_v(self) -> np.ndarray:
        return self.u_v - self.u_h_v

    @property
    def before_pct(self) -> float:
        return 100.0 * self.before_um / self.range_um

    @property
    def after_pct(self) -> float:
        return 100.0 * self.after_um / self.range_um

    @property
    def linearity_pct(self) -> float:
        return 100.0 * self.linearity_um / self.range_um

    def summary(self) -> str:
        return (f"{self.name:24s} hysteresis {self.before_um:.3f} µm ({self.before_pct:.2f} %) → "
                f"{self.after_um:.3f} µm ({self.after_pct:.2f} %); linearity {self.linearity_um:.3f} µm "
                f"({self.linearity_pct:.2f} %) of {self.range_um:.2f} µm")

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "range_um": self.range_um, "before_um": self.before_um,
                "after_um": self.after_um, "linearity_um": self.linearity_um, "before_pct": self.before_pct,
                "after_pct": self.after_pct, "linearity_pct": self.linearity_pct,
                "initialised": self.initialised, "figure": str(self.figure) if self.figure else None}


def run_experiment(bridge: Bridge, params: DahlParams, exp: Experiment,
                   config: ValidationConfig = ValidationConfig(), *, out_dir: str | Path | None = None,
                   rec: Any = None, progress: Progress | None = None) -> ValidationResult:
    """Play one experiment through the Bridge and evaluate the model's compensation on it."""
    c = config
    hold = c.init.bottom_v if exp.initialise else exp.start_v
    model = DahlModel(params)
    lead_in: list[Played] = []          # samples between the known state and the experiment
    with OpenLoopSession(bridge, rate_hz=c.init.sample_rate_hz, u_min_v=c.init.bottom_v, u_max_v=c.init.top_v,
                         hold_v=hold, rec=rec, progress=progress) as s:
        if exp.history_v:
            s.play(through(list(exp.history_v), s.last_u_v, c.rate_v_per_s, s.rate_hz), "unknown history")
        if exp.initialise:
            init = run_initialisation(s, c.init, model)
        if s.last_u_v != exp.start_v:
            lead_in.append(s.play(through([exp.start_v], s.last_u_v, c.rate_v_per_s, s.rate_hz), "to the start"))
        lead_in.append(s.hold(0.1, "start"))
        p = s.play(through(list(exp.levels_v), exp.start_v, c.rate_v_per_s, s.rate_hz), exp.name)
        if s.last_u_v != hold:
            s.play(through([hold], s.last_u_v, c.rate_v_per_s, s.rate_hz), "back to the hold")
    y_lead = np.concatenate([q.y_um for q in lead_in])
    if exp.initialise:
        model.reset_initialised(init.y_bottom_um)
    else:
        model.reset_unknown(float(np.mean(lead_in[-1].y_um)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnknownStateWarning)   # intended here: the experiment tests it
        if exp.initialise:
            model.evaluate(y_lead)                             # follow the way to the start
        u_h = model.hysteretic_v(p.y_um)
    return _evaluate(exp, p, u_h, c, out_dir)


def _evaluate(exp: Experiment, p: Played, u_h: np.ndarray, c: ValidationConfig,
              out_dir: str | Path | None) -> ValidationResult:
    v = p.u_v - u_h
    rng = c.range_um if c.range_um is not None else float(np.ptp(p.y_um))
    res = ValidationResult(
        name=exp.name, title=exp.title or exp.name, t_s=p.t_s - p.t_s[0], u_v=p.u_v, y_um=p.y_um,
        true_um=p.true_um, u_h_v=u_h, range_um=rng,
        before_um=hysteresis_width_um(p.u_v, p.y_um),
        after_um=hysteresis_width_um(v, p.y_um, x_cmd=p.u_v),
        linearity_um=linearity_residual_um(v, p.y_um, x_cmd=p.u_v), initialised=exp.initialise)
    if out_dir is not None:
        res.figure = save_figure(res, Path(out_dir) / f"validation-{exp.name}.png")
    return res


def validate(bridge: Bridge, params: DahlParams, config: ValidationConfig = ValidationConfig(), *,
             names: tuple[str, ...] | None = None, out_dir: str | Path | None = None, rec: Any = None,
             progress: Progress | None = None) -> dict[str, ValidationResult]:
    """Run the §2.5 experiments (all by default) in order; each initialises unless it tests not doing so."""
    exps = experiments(config.bottom_v, config.top_v)
    chosen = names if names is not None else tuple(exps)
    unknown = [n for n in chosen if n not in exps]
    if unknown:
        raise ConfigError(f"unknown validation experiment(s) {unknown}; choose from {sorted(exps)}")
    return {n: run_experiment(bridge, params, exps[n], config, out_dir=out_dir, rec=rec, progress=progress)
            for n in chosen}


def save_figure(res: ValidationResult, path: Path) -> Path:
    """The four panels of figure 2.9: input, output, hysteresis before and after compensation."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(2, 2, figsize=(10, 7.5))
    ax[0, 0].plot(res.t_s, res.u_v, lw=0.8)
    ax[0, 0].set(xlabel="time (s)", ylabel="input u (V)", title="(a) input")
    ax[0, 1].plot(res.t_s, res.y_um, lw=0.8)
    ax[0, 1].set(xlabel="time (s)", ylabel="output y (µm)", title="(b) output")
    ax[1, 0].plot(res.u_v, res.y_um, lw=0.6)
    ax[1, 0].set(xlabel="u (V)", ylabel="y (µm)",
                 title=f"(c) before: {res.before_um:.3f} µm ({res.before_pct:.1f} %)")
    v = res.compensated_v
    ax[1, 1].plot(v, res.y_um, lw=0.6)
    ax[1, 1].set(xlabel="u - u_h(y) (V)", ylabel="y (µm)",
                 title=f"(d) after: {res.after_um:.3f} µm ({res.after_pct:.2f} %)")
    for a in ax.flat:
        a.grid(True, lw=0.3)
    fig.suptitle(res.title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
