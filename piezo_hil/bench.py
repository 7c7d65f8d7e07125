"""The headline benchmark: every result row of the thesis, every controller, on the twin, in one go.

    rows = run_bench(BenchOptions())              # or: piezo-hil bench, scripts/bench_tracking.py
    print(format_table(rows)); Path("docs/results.md").write_text(markdown(rows, opts))

What one run does:

1. identifies the extended Dahl model on the twin's major loop (-2 → 7 → -2 V at 0.1 V/s after a
   full-loop initialisation, 1 kHz), as ``piezo-hil identify`` does;
2. for each rate and start input it needs (50 kHz for chapter 3, 10 kHz for chapter 4; 0 V or
   -2 V), plays one full-loop initialisation (0 → 10 → -2 V at ``init_rate_v_per_s``, 10 s hold,
   then to the start input and 1 s there) on a fresh twin and keeps a copy of that initialised
   bridge (the twin is in-process, so the copy is the exact state);
3. each row starts from its own copy, tracks ``periods`` periods in servo mode through the
   Bridge, and reports L2[e], e_M, e_F (§3.4.3) and Table 3.3's max error % / MSE on the
   measured and the true position, beside the thesis's figures;
4. the per-tick cost of each controller: its ``step`` replayed over the run's own samples,
   timed in this process (CPU-bound, noisy on a shared machine).

Two noise floors of e_F (docs/control.md, "Noise floors"):

* open loop (``noise_floor_nm``): the stage held still after the initialisation, no controller,
  max |y - mean y| over windows of two 100 Hz periods, mean over the windows;
* closed loop (``closed_loop_floor``, for the rows marked ``closed_floor``, §4.5.2's sine rows): a
  fresh controller of the row, from the same initialised state, at the same rate, holding the
  sine's start point (a :class:`Hold` set point, nothing to track): e_F of that hold exactly as
  the row's, and the mean over windows. In a feedback loop the sensor noise n reaches the measured
  error as S·n; Bode's sensitivity integral makes the mean of |S|² at least 1, so no controller's
  measured error is quieter than the open-loop floor, and the closed-loop one is what a controller
  can reach;
* the noise while tracking (``tracking_noise``, the same rows): the row run again from the same
  state on a twin that differs only in its draw of the noise (``partner_bridge``), and
  (e_a - e_b)/√2: the part of the row's error that is noise, none of its periodic residual.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piezo_hil.control.arc import ARC, ARCConfig, ARCFeedforward, DisturbanceFeedforward
from piezo_hil.control.harmonic import arc_displacement_harmonics, arc_time_harmonics
from piezo_hil.control.pid import PID, PIDConfig
from piezo_hil.control.smc import SlidingModeFF, SMCConfig
from piezo_hil.hal import BridgeConfig, open_bridge
from piezo_hil.metrics import NoiseFloor, TrackingMetrics
from piezo_hil.models.dahl import DahlModel, DahlParams
from piezo_hil.procedures.initialise import InitConfig
from piezo_hil.procedures.track import StartConfig, full_loop_initialise, track
from piezo_hil.trajectories import Hold, PseudoTriangle, Sine, Trajectory, table_3_2

Thesis = tuple[float | None, float | None, float | None]     # e_M, L2, e_F (nm)


@dataclass(frozen=True)
class BenchOptions:
    init_rate_v_per_s: float = 0.1      # the thesis's; larger is faster and still a full loop
    hold_s: float = 10.0
    periods: float = 20.0
    seed: int = 1
    url: str = "twin://"
    rows: tuple[str, ...] = ()          # substrings of row names to keep (empty: all)
    cost_ticks: int = 10_000
    keep_results: bool = False          # keep each row's TrackResult in RowResult.extra["result"]


@dataclass
class Row:
    case: str                            # the thesis's case (groups rows)
    controller: str
    make: Callable[[RowContext], Any]        # the controller, from what was identified (RowContext)
    traj: Trajectory
    rate_hz: int
    thesis: Thesis = (None, None, None)
    start_v: float = 0.0
    anchor_offset_um: float = 0.0
    table33: tuple[str, str] | None = None   # (Bashash & Jalili max% / MSE, thesis ARC + Dahl FF max% / MSE)
    periods: float | None = None             # None: BenchOptions.periods
    needs_dynamics: bool = False             # the row uses the identified step: identify it before the rows run
    closed_floor: bool = False               # also measure the row's closed-loop noise floor (closed_loop_floor)


@dataclass
class RowResult:
    row: Row
    measured: TrackingMetrics | None = None
    true: TrackingMetrics | None = None
    cost_us: float | None = None
    wall_s: float = 0.0
    error: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.row.case} | {self.row.controller}"


# --- what the rows' controllers are built from -------------------------------------------------
class BenchContext:
    """What was identified on the twin in this run, for the rows' controller factories.

    * ``params``: the extended Dahl model of the major loop (:func:`identify_model`);
    * :meth:`step_fit`: §3.2.2's 2 V step from the initialised state at 0 V, fitted; identified on
      first use, once per run;
    * :meth:`ku`: k_u of §3.3.1, the chord slope of a quasi-static loop of the row's span from its
      start input (``loop_slope``), measured on a copy of the row's initialised bridge; cached per
      (rate, start input, span);
    * :meth:`held`: the initialised bridge of a (rate, start input), kept for the run (each row
      tracks on a copy).
    """

    def __init__(self, opts: BenchOptions, params: DahlParams, step_fit: Any = None) -> None:
        self.opts = opts
        self.params = params
        self._step = step_fit
        self._ku: dict[tuple[int, float, float], float] = {}
        self._held: dict[tuple[int, float], Any] = {}

    def step_fit(self) -> Any:
        if self._step is None:
            self._step = identify_step(self.opts)
        return self._step

    def held(self, rate_hz: int, start_v: float) -> Any:
        key = (int(rate_hz), float(start_v))
        if key not in self._held:
            self._held[key] = initialised_bridge(self.opts, *key)
        return self._held[key]

    def held_keys(self) -> list[tuple[int, float]]:
        return list(self._held)

    def ku(self, rate_hz: int, start_v: float, span_um: float) -> float:
        from piezo_hil.identification.dynamics import loop_slope

        key = (int(rate_hz), float(start_v), round(float(span_um), 6))
        if key not in self._ku:
            b = copy.deepcopy(self.held(rate_hz, start_v))
            try:
                self._ku[key] = loop_slope(b, span_um, start_v).ku_um_per_v
            finally:
                b.close()
        return self._ku[key]

    def row(self, r: Row) -> RowContext:
        from piezo_hil.procedures.build import trajectory_span_um
        return RowContext(self, r.rate_hz, r.start_v, trajectory_span_um(r.traj))

    def close(self) -> None:
        for b in self._held.values():
            b.close()
        self._held.clear()


@dataclass(frozen=True)
class RowContext:
    """One row's view of the :class:`BenchContext`: its rate, start input and span."""

    bench: BenchContext
    rate_hz: int
    start_v: float
    span_um: float

    @property
    def params(self) -> DahlParams:
        return self.bench.params

    @property
    def step_fit(self) -> Any:
        return self.bench.step_fit()

    @property
    def ku(self) -> float:
        """k_u of the row's loop (µm/V)."""
        return self.bench.ku(self.rate_hz, self.start_v, self.span_um)

    def identified(self, cfg: ARCConfig, ku_um_per_v: float | None = None) -> ARCConfig:
        """``cfg`` with θ̂1..θ̂3(0) from the identified step and k_u (the row's, unless given)."""
        from piezo_hil.identification.dynamics import with_identified_theta0
        return with_identified_theta0(cfg, self.step_fit, self.ku if ku_um_per_v is None else ku_um_per_v)

    def dynamics(self) -> Any:
        """The inverse of the identified step dynamics (g_d = H⁻¹ y_d, ``StageDynamicsInverse``)."""
        from piezo_hil.control.arc import StageDynamicsInverse
        return StageDynamicsInverse.from_step_fit(self.step_fit)


# --- controllers (the settings the control docs explain) ------------------------------------------
def _scaled(cfg: ARCConfig, span_um: float) -> ARCConfig:
    """Γ of the first three entries scaled by (2.4/span)²: the thesis's Γ is for a 2.4 µm span and the
    regressor grows with the span."""
    s = (2.4 / span_um) ** 2
    g = cfg.gamma
    return cfg.with_(gamma=(g[0] * s, g[1] * s, g[2] * s) + tuple(g[3:]))


def arc_thesis(_c: RowContext) -> ARC:
    """§3.4.1's settings as printed (for the thesis's stage): θ̂(0) = [1.6, 600, 600, 0], k = 7000."""
    return ARC(ARCConfig.thesis_ch3())


def arc_identified(c: RowContext) -> ARC:
    """§3.4.1's gains and bounds with θ̂1..θ̂3(0) identified (step fit, k_u of the row's loop) and
    θ̂4(0) at rest where the stage starts (the identified configuration a tracking run loads)."""
    return ARC(c.identified(ARCConfig.thesis_ch3()).with_(theta4_at_rest=True))


def arc_span(span_um: float) -> Callable[[RowContext], ARC]:
    return lambda _c: ARC(_scaled(ARCConfig.thesis_ch3(), span_um))


def arc_dahl(span_um: float, dynamics: bool = False, identified: bool = False) -> Callable[[RowContext], ARC]:
    """§3.5: ARC + Dahl disturbance feedforward. With the hysteresis fed forward the slope the ARC
    sees is the model's k, so the bounds come from ku = (0.7, 1.2)·k (§3.4.1's way). Given the
    ``dynamics``, the model is driven at the hysteresis output g_d = H⁻¹ y_d of the identified step
    (``StageDynamicsInverse``, docs/control.md) instead of at y_d. With ``identified``, θ̂1..θ̂3(0)
    come from the identified step with k_u = the model's k (the slope left once the hysteresis is fed
    forward) and θ̂4(0) is at rest where the stage starts."""
    from piezo_hil.identification.dynamics import PhysicalRanges, arc_config_from_ranges

    def make(c: RowContext) -> ARC:
        p = c.params
        cfg = arc_config_from_ranges(PhysicalRanges(ku=(0.7 * p.k, 1.2 * p.k), offset=1.0))
        if identified:
            cfg = c.identified(cfg, p.k).with_(theta4_at_rest=True)
        model = DahlModel(p)
        model.reset_initialised()           # the state the full-loop initialisation leaves
        dyn = c.dynamics() if dynamics else None
        return ARCFeedforward(_scaled(cfg, span_um), DisturbanceFeedforward.from_dahl(model), dynamics=dyn)
    return make


def arc_time(freq_hz: float, harmonics: Sequence[int] = (1, 3, 5)) -> Callable[[RowContext], ARC]:
    """§4.5.1's settings as printed (for the thesis's stage): k = 8000, Γ 2e6 for θ̂4 and the harmonics."""
    return lambda _c: arc_time_harmonics(freq_hz, tuple(harmonics))


def arc_time_scaled(freq_hz: float, harmonics: Sequence[int] = (1, 3, 5)) -> Callable[[RowContext], ARC]:
    """§4.5.1's settings with θ̂1..θ̂3(0) identified, θ̂4(0) at rest, and k and Γ scaled by θ̂1(0)/1.6:
    eq. 3.23's error dynamics (k/θ1, Γ/θ1) as the thesis chose them for θ1 = 1.6, kept at the
    identified θ1 (the loop gain, k times the stage's slope, is then what the thesis had)."""
    def make(c: RowContext) -> ARC:
        cfg = c.identified(ARCConfig.thesis_ch4(tuple(harmonics))).with_(theta4_at_rest=True)
        r = cfg.theta0[0] / 1.6
        return arc_time_harmonics(freq_hz, tuple(harmonics), cfg.with_(k=cfg.k * r, gamma=tuple(g * r for g in cfg.gamma)))
    return make


@dataclass(frozen=True)
class HarmonicTuning:
    """Time-harmonic ARC settings tuned for the twin (scripts/harmonic_tuning_study.py,
    scripts/noise_floor_study.py --rows tune, docs/control.md): a lower k than §4.5.1's 8000 (a
    damped loop feeds less sensor noise back: e_F is mostly noise), harmonics 1..9 (odd and even:
    the twin's loop is asymmetric; 7 and 9 lie at and above the crossover), each adapted on the
    basis turned by ψ_n, the phase of the path from v to e at n·f from the identified dynamics
    (``harmonic_adapt_phases``), so that every resonator converges whatever its frequency; slower
    θ̂1..θ̂3 adaptation than the thesis's (4, 4e5, 4e5), γ4 1.5e6 (the thesis's 2e6), Γ 2e5 for the
    harmonics, amplitudes bounded at ±500 like the first pair of §4.5.1, θ̂(0) identified, θ̂4(0)
    at rest."""

    harmonics: tuple[int, ...] = tuple(range(1, 10))
    # twin 2.1.0 (docs/control.md): k 3750 and γ4 1.5e6; on 2.0.0 k 3500 and γ4 2e6, which the extra loop lag at
    # 10 kHz of 2.1.0 takes to L2 6.60 nm (the acceptance's 6.54 missed)
    k: float = 3750.0
    gamma_theta: tuple[float, float, float, float] = (4.0, 4e5, 4e5, 1.5e6)
    gamma_harmonic: float = 2e5
    amplitude_bound: float = 500.0
    eps: float = 1e10
    d_max: float = 500.0

    def config(self) -> ARCConfig:
        m = len(self.harmonics)
        base = ARCConfig.thesis_ch4(self.harmonics)
        return base.with_(k=self.k, eps=self.eps, d_max=self.d_max,
                          gamma=self.gamma_theta + (self.gamma_harmonic,) * (2 * m),
                          theta_min=base.theta_min[:4] + (-self.amplitude_bound,) * (2 * m),
                          theta_max=base.theta_max[:4] + (self.amplitude_bound,) * (2 * m))


TWIN_HARMONICS = HarmonicTuning()


def arc_time_twin(freq_hz: float, tuning: HarmonicTuning = TWIN_HARMONICS) -> Callable[[RowContext], ARC]:
    """The time-harmonic ARC with :class:`HarmonicTuning`, θ̂(0) and ψ_n from what was identified."""
    from piezo_hil.control.harmonic import harmonic_adapt_phases

    def make(c: RowContext) -> ARC:
        cfg = c.identified(tuning.config()).with_(theta4_at_rest=True)
        psi = harmonic_adapt_phases(freq_hz, tuning.harmonics, cfg, c.step_fit, c.ku, c.rate_hz)
        return arc_time_harmonics(freq_hz, tuning.harmonics, cfg, psi)
    return make


def arc_disp(span_um: float) -> Callable[[RowContext], ARC]:
    """§4.6, first harmonic of displacement over twice the span, Γ scaled for the larger regressor."""
    def make(_c: RowContext) -> ARC:
        s = (2.4 / span_um) ** 2
        base = ARCConfig.thesis_ch4((1,))
        g = base.gamma
        cfg = base.with_(gamma=(g[0] * s, g[1] * s, g[2] * s, g[3], 2e5, 2e5),
                         theta_min=base.theta_min[:4] + (-500.0,) * 2, theta_max=base.theta_max[:4] + (500.0,) * 2)
        return arc_displacement_harmonics(2.0 * span_um, cfg=cfg)
    return make


# --- the pseudo-triangle, 9 µm, 10 µm and Table 3.3 rows: settings found on the twin ----------------
# (``scripts/harmonics_study.py`` prints the sweeps they were chosen from; docs/control.md explains.)
def _amplitudes_within(cfg: ARCConfig, bound: float) -> ARCConfig:
    """All basis amplitudes within ±bound (§4.5.1 gives ±500, the last pair ±50)."""
    m = cfg.n_params - 4
    return cfg.with_(theta_min=cfg.theta_min[:4] + (-bound,) * m, theta_max=cfg.theta_max[:4] + (bound,) * m)


def arc_time_plain(freq_hz: float, harmonics: Sequence[int], k: float, gamma: tuple[float, float, float, float],
                  gamma_h: float, identified: bool = False) -> Callable[[RowContext], ARC]:
    """ARC + time harmonics (§4.3) with settings tuned on the twin: §4.5.1's ε, d_max and bounds (every
    amplitude within ±500), feedback gain ``k``, Γ = ``gamma`` for θ1..θ4 and ``gamma_h`` for every
    amplitude, θ̂4(0) at rest at the start point; with ``identified``, θ̂1..θ̂3(0) from the identified
    step and k_u of the row's loop (:meth:`RowContext.identified`)."""
    hs = tuple(harmonics)

    def make(c: RowContext) -> ARC:
        cfg = _amplitudes_within(ARCConfig.thesis_ch4(hs), 500.0)
        cfg = cfg.with_(k=k, gamma=tuple(gamma) + (gamma_h,) * (2 * len(hs)), theta4_at_rest=True)
        return arc_time_harmonics(freq_hz, hs, c.identified(cfg) if identified else cfg)
    return make


def arc_disp_twin(span_um: float, harmonics: Sequence[int], k: float,
                  identified: bool = False, gamma_h: float = 2e5) -> Callable[[RowContext], ARC]:
    """§4.6 with more displacement harmonics than the thesis's first one, at a lower k (the 9 µm
    loop's steep mid-branch leaves §4.5.1's k = 8000 little margin); Γ1..Γ4 as :func:`arc_disp`,
    ``gamma_h`` for the amplitudes, θ̂4(0) at rest; with ``identified``, θ̂1..θ̂3(0) from the identified
    step and k_u of the row's loop."""
    hs = tuple(harmonics)

    def make(c: RowContext) -> ARC:
        s = (2.4 / span_um) ** 2
        base = ARCConfig.thesis_ch4(tuple(range(1, len(hs) + 1)))
        g = base.gamma
        cfg = _amplitudes_within(base, 500.0).with_(
            k=k, gamma=(g[0] * s, g[1] * s, g[2] * s, g[3]) + (gamma_h,) * (2 * len(hs)), theta4_at_rest=True)
        return arc_displacement_harmonics(2.0 * span_um, hs, c.identified(cfg) if identified else cfg)
    return make


def identified_bounds(c: RowContext, cfg: ARCConfig) -> ARCConfig:
    """``cfg`` with θmin/θmax of θ1..θ4 derived (§3.4.1, ``arc_bounds``) from ranges about what was
    identified (``ranges_from_identified``: the step fit, the row's k_u × (0.74, 1.26), offset 0.1 ×
    the row's span) instead of the thesis's stage's; θ̂(0) is moved inside, the basis amplitudes'
    bounds are kept."""
    from piezo_hil.identification.dynamics import arc_config_from_ranges, ranges_from_identified

    return arc_config_from_ranges(ranges_from_identified(c.step_fit, c.ku, c.span_um), cfg)


def arc_disp_identified(span_um: float, harmonics: Sequence[int] = (1,), k: float = 7000.0) -> Callable[[RowContext], ARC]:
    """§4.6 (displacement harmonics over twice the span) with θ̂1..θ̂3(0) identified, θ̂4(0) at rest
    and the bounds of θ1..θ4 from ranges about the identified values (:func:`identified_bounds`);
    the gains of :func:`arc_disp_twin` (k, Γ1..3 scaled to the span, 2e5 for the amplitudes, ±500)."""
    def make(c: RowContext) -> ARC:
        base = arc_disp_twin(span_um, harmonics, k)(c)
        cfg = identified_bounds(c, base.cfg)
        return ARC(c.identified(cfg), base.basis)
    return make


def _dahl_ff_config(c: RowContext, span_um: float, n_extra: int = 0) -> ARCConfig:
    """:func:`arc_dahl`'s settings (chapter 3's, bounds from ku = (0.7, 1.2)·k of the model, Γ1..3
    scaled by (2.4/span)²) with ``n_extra`` basis amplitudes (θ̂(0) = 0, ±500, Γ 1e5) appended."""
    from piezo_hil.identification.dynamics import PhysicalRanges, arc_config_from_ranges

    b = ARCConfig.thesis_ch3()
    b = b.with_(theta0=b.theta0 + (0.0,) * n_extra, theta_min=b.theta_min + (-500.0,) * n_extra,
                theta_max=b.theta_max + (500.0,) * n_extra, gamma=b.gamma + (1e5,) * n_extra)
    p = c.params
    return _scaled(arc_config_from_ranges(PhysicalRanges(ku=(0.7 * p.k, 1.2 * p.k), offset=1.0), b), span_um)


def _dahl_ff(c: RowContext, cfg: ARCConfig, basis: Any = None) -> ARCFeedforward:
    """ARC + Dahl FF with the model driven at g_d = H⁻¹ y_d of the identified step."""
    model = DahlModel(c.params)
    model.reset_initialised()           # the state the full-loop initialisation leaves
    return ARCFeedforward(cfg, DisturbanceFeedforward.from_dahl(model), basis=basis, dynamics=c.dynamics())


def arc_dahl_identified(span_um: float, k: float = 6000.0) -> Callable[[RowContext], ARC]:
    """ARC + Dahl FF at g_d (:func:`arc_dahl` with ``dynamics``), θ̂1..θ̂3(0) from the identified step
    and the slope the ARC sees once the hysteresis is fed forward, the model's k (so θ̂1(0) =
    1/(b0 k) ≈ 0.55 instead of 1.6 clamped to θ1max ≈ 1.07), and θ̂4(0) at rest: both cut the
    first-period transient, which is what Table 3.3's max error measures. Feedback gain ``k`` = 6000
    instead of 7000: from the identified θ̂(0) the 7000 loop rings on the steep mid-branch (e_F 12-20
    nm on (a), (b), 10 µm), 6000 keeps its margin (docs/control.md)."""
    def make(c: RowContext) -> ARC:
        cfg = c.identified(_dahl_ff_config(c, span_um), ku_um_per_v=c.params.k).with_(k=k, theta4_at_rest=True)
        return _dahl_ff(c, cfg)
    return make


def arc_time_dahl(freq_hz: float, span_um: float, harmonics: Sequence[int], k: float) -> Callable[[RowContext], ARC]:
    """ARC + Dahl FF at g_d (§3.5) with time harmonics (§4.3) on top: the model takes the hysteresis,
    the harmonics what the model and the ARC leave of the periodic error. θ̂4(0) at rest."""
    hs = tuple(harmonics)

    def make(c: RowContext) -> ARC:
        from piezo_hil.control.harmonic import TimeHarmonics
        cfg = _dahl_ff_config(c, span_um, 2 * len(hs)).with_(k=k, theta4_at_rest=True)
        return _dahl_ff(c, cfg, TimeHarmonics(freq_hz, hs))
    return make


def pid(rate_hz: int) -> Callable[[RowContext], PID]:
    """PI with a notch at the stage resonance (5.6 kHz) where the rate can carry it (below Nyquist)."""
    def make(_c: RowContext) -> PID:
        base = PIDConfig()
        ok = tuple(n for n in base.notches if n.freq_hz < 0.45 * rate_hz)
        return PID(PIDConfig(kp=base.kp, ki=base.ki, kd=base.kd, d_cutoff_hz=base.d_cutoff_hz, notches=ok))
    return make


def smc_linear(_c: RowContext) -> SlidingModeFF:
    return SlidingModeFF(SMCConfig(g_um_per_v=1.1))


def smc_dahl(c: RowContext) -> SlidingModeFF:
    """Bashash & Jalili's structure: the hysteresis inverse (here the identified Dahl model) ahead of
    an integral sliding mode designed on the gain left once the inverse removed the hysteresis."""
    p = c.params
    model = DahlModel(p)
    model.reset_initialised()
    return SlidingModeFF(SMCConfig(g_um_per_v=p.k), model)


# --- the rows -----------------------------------------------------------------------------------
T31 = "2.4 um 100 Hz sine, 50 kHz (Table 3.1)"
T452 = "2.4 um 100 Hz sine, 10 kHz (§4.5.2)"
TRI = "2.4 um 50 Hz pseudo-triangle, 10 kHz (§4.5.2)"
D9 = "9 um 100 Hz sine, 10 kHz (§4.6.2)"
S10 = "10 um 100 Hz sine, 50 kHz (§3.5.1)"
TABLE_3_3 = {  # profile: (Bashash & Jalili max % / MSE, thesis ARC + Dahl FF max % / MSE)
    "a": ("1.04 / 0.03", "1.1 / 3.7e-5"), "b": ("0.84 / 0.02", "0.76 / 4.0e-5"),
    "c": ("1.40 / 0.03", "2.4 / 1.1e-4"), "d": ("1.16 / 0.02", "1.9 / 5.5e-5"),
    "e": ("2.32 / 0.07", "4.2 / 1.8e-5"), "f": ("1.83 / 0.03", "3.0 / 7.0e-5"),
}

TABLE_3_3_PERIODS = {"a": 4, "b": 2, "c": 10, "d": 5, "e": 20, "f": 10}   # 0.2-2 s of each profile


_G9 = (8.0 * (2.4 / 9.0) ** 2, 8e5 * (2.4 / 9.0) ** 2, 8e5 * (2.4 / 9.0) ** 2, 2e6)   # §4.5.1's Γ1..4, Γ1..3 scaled to 9 µm
# :class:`HarmonicTuning` (ψ_n-turned adaptation) for the pseudo-triangle: its sharp turnarounds need odd
# harmonics far above the crossover (to 19, 950 Hz), which ψ_n lets converge; the amplitudes adapt slower
# (1e5) than the sine's. For the 9 µm sine: harmonics 1..5 (1..9 diverge there), Γ1..3 scaled to 9 µm.
TRI_HARMONICS = HarmonicTuning(harmonics=tuple(range(1, 20, 2)), k=3500.0, gamma_theta=(4.0, 4e5, 4e5, 2e6),
                               gamma_harmonic=1e5)
D9_HARMONICS = HarmonicTuning(harmonics=(1, 2, 3, 4, 5), k=3500.0, gamma_theta=_G9, gamma_harmonic=3e5)
# The 9 µm displacement-harmonic row (harmonics 1, 2, 3): k 6000 and amplitudes at Γ 1e5. On twin 2.1.0
# (17 µs more loop lag at 10 kHz than 2.0.0) k 7000 rings at about 1 kHz and does not settle (e_F 1.2 µm);
# 6000 is stable, and lower k only raises e_F (docs/control.md, the 9 µm section).
D9_DISP = arc_disp_twin(9.0, (1, 2, 3), 6000.0, gamma_h=1e5)


def all_rows() -> list[Row]:
    sine = Sine(2.4, 100.0)
    tri = PseudoTriangle(2.4, 50.0)
    sine9 = Sine(9.0, 100.0)
    rows = [
        Row(T31, "ARC, thesis's settings (§3.4.1)", arc_thesis, sine, 50_000, (50.4, 7.08, 10.3)),
        Row(T31, "ARC, identified θ̂(0)", arc_identified, sine, 50_000, (50.4, 7.08, 10.3)),
        Row(T31, "ARC + Dahl FF at y_d, identified θ̂(0)", arc_dahl(2.4, identified=True), sine, 50_000),
        Row(T31, "ARC + Dahl FF at g_d = H⁻¹ y_d, identified θ̂(0)", arc_dahl(2.4, dynamics=True, identified=True),
            sine, 50_000, needs_dynamics=True),
        Row(T31, "PID + notch (baseline)", pid(50_000), sine, 50_000),
        Row(T31, "SMC + Dahl inverse (baseline)", smc_dahl, sine, 50_000),
        Row(T31, "SMC + linear inverse (baseline)", smc_linear, sine, 50_000),
        Row(T452, "ARC + time harmonics 1,3,5, thesis's settings (§4.5.1)", arc_time(100.0), sine, 10_000,
            (33.6, 4.36, 3.07), closed_floor=True),
        Row(T452, "ARC + time harmonics 1,3,5, identified θ̂(0), k and Γ × θ̂1(0)/1.6", arc_time_scaled(100.0),
            sine, 10_000, (33.6, 4.36, 3.07), closed_floor=True),
        Row(T452, "ARC + time harmonics 1..9, twin-tuned, identified θ̂(0) and ψ_n", arc_time_twin(100.0),
            sine, 10_000, (33.6, 4.36, 3.07), closed_floor=True),
        Row(T452, "ARC, identified θ̂(0)", arc_identified, sine, 10_000, closed_floor=True),
        Row(T452, "PI, no notch above Nyquist (baseline)", pid(10_000), sine, 10_000),
        Row(TRI, "ARC + time harmonics 1,3,5, thesis's settings", arc_time(50.0), tri, 10_000, (None, None, 7.22)),
        Row(TRI, "ARC + time harmonics 1,3,…,19, twin-tuned, identified θ̂(0) and ψ_n",
            arc_time_twin(50.0, TRI_HARMONICS), tri, 10_000, (None, None, 7.22)),
        Row(TRI, "ARC + time harmonics 1,3,…,7 + Dahl FF at g_d, twin-tuned",
            arc_time_dahl(50.0, tri.span_um, (1, 3, 5, 7), 6000.0), tri, 10_000, (None, None, 7.22), needs_dynamics=True),
        Row(TRI, "ARC", arc_thesis, tri, 10_000),
        Row(D9, "ARC + displacement harmonic 1, thesis's settings", arc_disp(9.0), sine9, 10_000, (None, None, 23.0),
            start_v=-2.0, anchor_offset_um=1.5),
        Row(D9, "ARC + displacement harmonics 1,2,3, twin-tuned", D9_DISP, sine9,
            10_000, (None, None, 23.0), start_v=-2.0, anchor_offset_um=1.5),
        Row(D9, "ARC + time harmonics 1..5, twin-tuned, identified θ̂(0) and ψ_n", arc_time_twin(100.0, D9_HARMONICS),
            sine9, 10_000, (None, None, 23.0), start_v=-2.0, anchor_offset_um=1.5),
        Row(D9, "ARC + Dahl FF at g_d = H⁻¹ y_d", arc_dahl(9.0, dynamics=True), sine9, 10_000, (None, None, 23.0),
            start_v=-2.0, anchor_offset_um=1.5, needs_dynamics=True),
        Row(D9, "ARC + Dahl FF at g_d, identified θ̂(0)", arc_dahl_identified(9.0), sine9, 10_000, (None, None, 23.0),
            start_v=-2.0, anchor_offset_um=1.5, needs_dynamics=True),
        Row(D9, "ARC", arc_span(9.0), sine9, 10_000, start_v=-2.0, anchor_offset_um=1.5),
        Row(S10, "ARC + Dahl FF", arc_dahl(10.0), Sine(10.0, 100.0), 50_000, (None, None, 16.0),
            start_v=-2.0, anchor_offset_um=1.5),
        Row(S10, "ARC + Dahl FF at g_d = H⁻¹ y_d", arc_dahl(10.0, dynamics=True), Sine(10.0, 100.0), 50_000, (None, None, 16.0),
            start_v=-2.0, anchor_offset_um=1.5, needs_dynamics=True),
        Row(S10, "ARC + Dahl FF at g_d, identified θ̂(0)", arc_dahl_identified(10.0), Sine(10.0, 100.0), 50_000,
            (None, None, 16.0), start_v=-2.0, anchor_offset_um=1.5, needs_dynamics=True),
        Row(S10, "ARC", arc_span(10.0), Sine(10.0, 100.0), 50_000, start_v=-2.0, anchor_offset_um=1.5),
        Row(S10, "SMC + Dahl inverse (baseline)", smc_dahl, Sine(10.0, 100.0), 50_000,
            start_v=-2.0, anchor_offset_um=1.5),
    ]
    for prof, (bj, th) in TABLE_3_3.items():
        traj = table_3_2(prof)
        span = 6.0 if prof in "ace" else 8.0
        case = f"Table 3.3 profile ({prof}), 50 kHz"
        per = TABLE_3_3_PERIODS[prof]
        rows.append(Row(case, "ARC + Dahl FF", arc_dahl(span), traj, 50_000, start_v=-2.0, anchor_offset_um=1.5,
                        table33=(bj, th), periods=per))
        rows.append(Row(case, "ARC + Dahl FF at g_d, identified θ̂(0)", arc_dahl_identified(span), traj, 50_000,
                        start_v=-2.0, anchor_offset_um=1.5, table33=(bj, th), periods=per, needs_dynamics=True))
        rows.append(Row(case, "SMC + Dahl inverse (baseline)", smc_dahl, traj, 50_000, start_v=-2.0,
                        anchor_offset_um=1.5, table33=(bj, th), periods=per))
    return rows


# --- running ------------------------------------------------------------------------------------
def identify_model(opts: BenchOptions, rate_hz: int = 1000) -> DahlParams:
    """The twin's extended Dahl model from its major loop -2 → 7 → -2 V at 0.1 V/s after a full-loop
    initialisation (the procedure of ``piezo-hil identify``)."""
    from piezo_hil.identification.hysteresis import fit_outer_loop, outer_loop

    b = open_bridge(f"{opts.url}?seed={opts.seed}")
    try:
        full_loop_initialise(b, InitConfig(rate_v_per_s=opts.init_rate_v_per_s, hold_s=opts.hold_s),
                             StartConfig(start_v=-2.0, hold_s=0.0), rate_hz=rate_hz, bridge_opts=BENCH_BRIDGE)
        b.configure(BridgeConfig(sample_rate_hz=rate_hz, safe_v=-2.0, **BENCH_BRIDGE))
        b.arm()
        n = int(round(9.0 / 0.1 * rate_hz))
        u = np.concatenate([np.linspace(-2.0, 7.0, n + 1), np.linspace(7.0, -2.0, n + 1)[1:]])
        y = b.stream(u).y_um
        b.disarm()
    finally:
        b.close()
    return fit_outer_loop(outer_loop(np.arange(u.size) / rate_hz, u, y, "twin major loop")).params


# The twin runs in this process in lockstep: its watchdog only guards against a stalled host, and
# a busy shared machine can stall this one for a second. A bench keeps the configured one.
BENCH_BRIDGE = {"watchdog_s": 10.0}


def identify_step(opts: BenchOptions, rate_hz: int = 50_000) -> Any:
    """§3.2.2's 2 V step from the initialised state at 0 V, fitted (``identification.dynamics``)."""
    from piezo_hil.identification.dynamics import step_response

    b = initialised_bridge(opts, rate_hz, 0.0)
    try:
        fit, _, _ = step_response(b, rate_hz=rate_hz)
    finally:
        b.close()
    return fit


def initialised_bridge(opts: BenchOptions, rate_hz: int, start_v: float) -> Any:
    """A fresh twin after the full-loop initialisation at ``rate_hz``, held (disarmed, safe output =
    the start input, so nothing moves) at ``start_v``."""
    b = open_bridge(f"{opts.url}?seed={opts.seed}")
    full_loop_initialise(b, InitConfig(rate_v_per_s=opts.init_rate_v_per_s, hold_s=opts.hold_s),
                         StartConfig(start_v=start_v, hold_s=1.0), rate_hz=rate_hz, bridge_opts=BENCH_BRIDGE)
    return b


def controller_cost_us(make: Callable[[RowContext], Any], ctx: RowContext, res: Any, rate_hz: int,
                       ticks: int, repeats: int = 3) -> float:
    """Per-tick cost of ``step`` (µs), replayed over the run's own measurements and references;
    the least of ``repeats`` passes (the others carry the machine's noise)."""
    n = min(ticks, res.y_um.size)
    y = res.y_um[:n].tolist()
    yd = res.yd_um[:n]
    ydd = (np.gradient(yd) * rate_hz).tolist()
    yd_l = yd.tolist()
    dt = 1.0 / rate_hz
    best = math.inf
    for _ in range(repeats):
        ctrl = make(ctx)
        ctrl.reset(y[0], float(res.u0_v))
        step = ctrl.step
        t0 = time.perf_counter()
        for k in range(n):
            step(y[k], (yd_l[k], ydd[k], 0.0), dt)
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def noise_floor_nm(bridge: Any, rate_hz: int, start_v: float, period_s: float = 0.01, hold_s: float = 2.0,
                   settle_s: float = 0.5, bridge_opts: dict[str, Any] | None = None) -> float:
    """The open-loop sensor-noise floor of e_F (nm) on ``bridge`` as it is (initialised, held at
    ``start_v``; the caller passes a copy if it wants to keep it): the stage held still for ``hold_s``,
    no controller, the first ``settle_s`` dropped (:func:`held_record_um`), then
    :func:`piezo_hil.metrics.noise_floor_nm` over windows of two periods. The bridge is closed."""
    from piezo_hil.metrics import noise_floor_nm as floor_of

    return floor_of(held_record_um(bridge, rate_hz, start_v, hold_s, settle_s, bridge_opts), rate_hz, 2.0 * period_s)


def held_record_um(bridge: Any, rate_hz: int, start_v: float, hold_s: float = 2.0, settle_s: float = 0.5,
                   bridge_opts: dict[str, Any] | None = None) -> np.ndarray:
    """The measured position (µm) of ``bridge`` as it is (initialised, held at ``start_v``), open loop
    at ``start_v`` for ``hold_s``, the first ``settle_s`` dropped. The bridge is closed at the end."""
    b = bridge
    try:
        b.configure(BridgeConfig(sample_rate_hz=rate_hz, safe_v=start_v, **(BENCH_BRIDGE if bridge_opts is None
                                                                            else bridge_opts)))
        b.arm()
        y = b.stream(np.full(int(hold_s * rate_hz), start_v)).y_um[int(settle_s * rate_hz):]
        b.disarm()
    finally:
        b.close()
    return np.asarray(y, dtype=float)


# The closed-loop floor's hold: twice the row's periods; the window statistic after this many periods.
CLOSED_FLOOR_PERIODS_FACTOR = 2.0
CLOSED_FLOOR_SETTLE_PERIODS = 10.0


def closed_loop_floor(make: Callable[[RowContext], Any], ctx: RowContext, bridge: Any, traj: Trajectory,
                      periods: float, keep: dict[str, Any] | None = None) -> NoiseFloor:
    """The closed-loop noise floor of a row: a fresh controller ``make(ctx)`` on ``bridge`` as it is
    (the row's initialised state, held at ``ctx.start_v``; pass a copy to keep it; closed at the end),
    at the row's rate, holding where the row starts (a :class:`Hold` of the row's period, anchored at
    the measured start like the row) for ``CLOSED_FLOOR_PERIODS_FACTOR`` × ``periods`` periods.
    e_F is that of the first ``periods`` periods, as the row's; the window statistic is taken after
    ``CLOSED_FLOOR_SETTLE_PERIODS`` periods (``piezo_hil.metrics.closed_loop_floor``). ``keep``
    receives the hold's TrackResult under "result"."""
    from piezo_hil.metrics import closed_loop_floor as floor_of

    if traj.period_s is None:
        raise ValueError(f"closed_loop_floor: {traj.name} has no period (e_F's window is two periods)")
    hold = Hold(0.0, traj.period_s)
    b = bridge
    try:
        res = track(b, make(ctx), hold, rate_hz=ctx.rate_hz, periods=CLOSED_FLOOR_PERIODS_FACTOR * periods,
                    initialise=None, start=None, held_v=ctx.start_v, bridge_opts=BENCH_BRIDGE)
    finally:
        b.close()
    if keep is not None:
        keep["result"] = res
    return floor_of(res.t_s, res.y_um, res.yd_um, traj.period_s, periods * traj.period_s,
                    min(CLOSED_FLOOR_SETTLE_PERIODS, periods / 2.0) * traj.period_s)


# The twin seed of the partner run that differs from the bench's only in its sensor noise.
NOISE_PARTNER_SEED_OFFSET = 1000


def partner_bridge(opts: BenchOptions, rate_hz: int, start_v: float) -> Any:
    """The initialised bridge of :func:`initialised_bridge` on a twin whose seed differs by
    ``NOISE_PARTNER_SEED_OFFSET``: the initialisation is open loop and only the sensor noise depends on
    the seed, so the stage is in exactly the same state; only the draw of the noise differs."""
    from dataclasses import replace
    return initialised_bridge(replace(opts, seed=opts.seed + NOISE_PARTNER_SEED_OFFSET), rate_hz, start_v)


def tracking_noise(make: Callable[[RowContext], Any], ctx: RowContext, bridge: Any, traj: Trajectory, periods: float,
                   anchor_offset_um: float, res_a: Any) -> NoiseFloor:
    """The noise the loop leaves while tracking: the row run again on ``bridge`` (the row's state
    with another draw of the noise, :func:`partner_bridge`; closed at the end) with a fresh
    controller from the same ``ctx``; ``piezo_hil.metrics.tracking_noise_floor`` of its error and
    the row's (``res_a``) over the last 10 periods."""
    from piezo_hil.metrics import tracking_noise_floor

    if traj.period_s is None:
        raise ValueError(f"tracking_noise: {traj.name} has no period")
    b = bridge
    try:
        res_b = track(b, make(ctx), traj, rate_hz=ctx.rate_hz, periods=periods, initialise=None, start=None,
                      held_v=ctx.start_v, anchor_offset_um=anchor_offset_um, bridge_opts=BENCH_BRIDGE)
    finally:
        b.close()
    return tracking_noise_floor(res_a.y_um - res_a.yd_um, res_b.y_um - res_b.yd_um, ctx.rate_hz, traj.period_s,
                                min(10, int(periods)))


@dataclass
class BenchRun:
    opts: BenchOptions
    results: list[RowResult]
    noise_floor_nm: dict[int, float]
    model: DahlParams | None
    wall_s: float
    context: BenchContext | None = None     # what was identified (its bridges are closed)


def select_rows(rows: Sequence[Row], words: Sequence[str]) -> list[Row]:
    """The rows whose "case | controller" contains one of ``words`` (case-insensitive); all if none."""
    if not words:
        return list(rows)
    return [r for r in rows if any(w.lower() in f"{r.case} | {r.controller}".lower() for w in words)]


def run_bench(opts: BenchOptions = BenchOptions(), rows: list[Row] | None = None,
              progress: Callable[[str, int, int], None] | None = None,
              should_stop: Callable[[], bool] | None = None) -> BenchRun:
    """Run the rows (all by default, filtered by ``opts.rows``); a row that fails is reported, the
    others still run. ``progress(name, i, n)`` before each row; ``should_stop()`` ends early."""
    t_start = time.perf_counter()
    rows = select_rows(all_rows() if rows is None else rows, opts.rows)
    if progress:
        progress("identifying the model", 0, len(rows) + 1)
    ctx = BenchContext(opts, identify_model(opts))
    if any(r.needs_dynamics for r in rows):
        ctx.step_fit()
    out: list[RowResult] = []
    partners: dict[tuple[int, float], Any] = {}      # the noise partners of the closed_floor rows' bridges
    try:
        for i, r in enumerate(rows):
            if should_stop is not None and should_stop():
                break
            if progress:
                progress(f"{r.case} | {r.controller}", i + 1, len(rows) + 1)
            t0 = time.perf_counter()
            rr = RowResult(r)
            try:
                rc = ctx.row(r)
                ctrl = r.make(rc)
                b = copy.deepcopy(ctx.held(r.rate_hz, r.start_v))
                try:
                    res = track(b, ctrl, r.traj, rate_hz=r.rate_hz, periods=r.periods or opts.periods,
                                initialise=None, start=None, held_v=r.start_v, anchor_offset_um=r.anchor_offset_um,
                                bridge_opts=BENCH_BRIDGE)
                finally:
                    b.close()
                rr.measured, rr.true = res.metrics.get("measured"), res.metrics.get("true")
                rr.extra["result"] = res if opts.keep_results else None
                rr.cost_us = controller_cost_us(r.make, rc, res, r.rate_hz, opts.cost_ticks)
                if r.closed_floor:
                    per = r.periods or opts.periods
                    try:
                        rr.extra["closed_floor"] = closed_loop_floor(
                            r.make, rc, copy.deepcopy(ctx.held(r.rate_hz, r.start_v)), r.traj, per)
                        key = (r.rate_hz, r.start_v)
                        if key not in partners:
                            partners[key] = partner_bridge(opts, *key)
                        rr.extra["tracking_noise"] = tracking_noise(r.make, rc, copy.deepcopy(partners[key]), r.traj,
                                                                    per, r.anchor_offset_um, res)
                    except Exception as exc:  # noqa: BLE001 - the row's own figures stand
                        rr.extra["closed_floor_error"] = f"{type(exc).__name__}: {exc}"
            except Exception as exc:  # noqa: BLE001 - a failing row is reported, the others still run
                rr.error = f"{type(exc).__name__}: {exc}"
            rr.wall_s = time.perf_counter() - t0
            out.append(rr)
        floors = {}
        keys = ctx.held_keys()
        for fs in sorted({k[0] for k in keys}):
            key = (fs, 0.0) if (fs, 0.0) in keys else next(k for k in keys if k[0] == fs)
            floors[fs] = noise_floor_nm(copy.deepcopy(ctx.held(*key)), fs, key[1])
    finally:
        ctx.close()
        for b in partners.values():
            b.close()
    return BenchRun(opts, out, floors, ctx.params, time.perf_counter() - t_start, ctx)


# --- output -------------------------------------------------------------------------------------
def _f(v: float | None, fmt: str = ".3g") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def _indices(m: TrackingMetrics | None) -> str:
    if m is None:
        return "–"
    return f"{m.e_M_nm:.1f} / {m.L2_nm:.2f} / {m.e_F_nm:.2f}"


def _t33(m: TrackingMetrics | None) -> str:
    return "–" if m is None else f"{m.max_error_pct:.2f} / {m.mse_um2:.1e}"


def open_floor_line(run: BenchRun) -> str:
    return ("Open-loop sensor-noise floor of e_F (the stage held after the initialisation, no controller; max "
            "|y - mean| over two 100 Hz periods, mean over the windows): "
            + ", ".join(f"{v:.2f} nm at {fs // 1000} kHz" for fs, v in run.noise_floor_nm.items()) + ".")


def closed_floor_line(run: BenchRun) -> str | None:
    """The closed-loop floors of the rows that measured one (e_F of the hold / mean over windows)."""
    got = [(rr, rr.extra.get("closed_floor"), rr.extra.get("closed_floor_error")) for rr in run.results
           if rr.row.closed_floor]
    if not got:
        return None
    parts = []
    for rr, fl, err in got:
        tn = rr.extra.get("tracking_noise")
        what = (f"failed ({err[:60]})" if fl is None else f"{fl.e_F_nm:.2f} / {fl.window_mean_nm:.2f}"
                + (f" / {tn.window_mean_nm:.2f} nm" if tn is not None else " / – nm"))
        parts.append(f"{rr.row.controller}: {what}")
    return ("Closed-loop floors of e_F, "
            + f"{got[0][0].row.case} (e_F of the hold / its mean over windows / the noise while tracking, mean over "
            "windows). Hold: the row's controller, fresh, from the same initialised state at the same rate, holding "
            "the sine's start point (nothing to track); e_F over the row's last two periods, and max |e| over two "
            "periods, mean over the windows after the first 10. Noise while tracking: the row run again from the "
            "same twin state with another draw of the sensor noise, (e_a - e_b)/√2 over the last 10 periods, "
            "max |·| over two periods, mean over the windows. " + "; ".join(parts) + ".")


def floor_note(run: BenchRun) -> str | None:
    """The twin-tuned harmonic row's e_F against both floors."""
    fs = 10_000
    for rr in run.results:
        fl = rr.extra.get("closed_floor")
        if rr.row.closed_floor and "twin-tuned" in rr.row.controller and fl is not None and rr.measured is not None:
            ef = rr.measured.e_F_nm
            open_v = run.noise_floor_nm.get(fs)
            vs_open = f"{ef / open_v:.2f}× the open-loop floor ({open_v:.2f} nm), " if open_v else ""
            tn = rr.extra.get("tracking_noise")
            vs_tn = ""
            if tn is not None:
                left = ("what is left is the noise" if ef <= 1.05 * tn.window_mean_nm
                        else f"{ef - tn.window_mean_nm:.2f} nm above it")
                vs_tn = (f", and {ef / tn.window_mean_nm:.2f}× the noise its loop leaves while tracking "
                         f"({tn.window_mean_nm:.2f} nm: {left})")
            return (f"- Noise floors: the twin-tuned harmonic row's e_F {ef:.2f} nm is {vs_open}"
                    f"{ef / fl.e_F_nm:.2f}× the e_F of its own controller holding still ({fl.e_F_nm:.2f} nm), "
                    f"{ef / fl.window_mean_nm:.2f}× that hold's mean over windows ({fl.window_mean_nm:.2f} nm){vs_tn}. No "
                    "feedback loop's measured error is quieter than the open-loop floor (Bode's sensitivity "
                    "integral: the sensor noise reaches e as S·n with mean |S|² ≥ 1); the closed-loop floors are "
                    "what this controller reaches with nothing to track, and the part of its error that is noise "
                    "while it tracks (docs/control.md, \"Noise floors\"). "
                    "e_F is one window's max of mostly noise: it scatters by about ±1 nm from seed to seed "
                    "(scripts/noise_floor_study.py).")
    return None


def floor_lines(run: BenchRun) -> list[str]:
    """The lines under the table: the open-loop floor, then the closed-loop floors."""
    out = [open_floor_line(run)]
    c = closed_floor_line(run)
    if c:
        out += ["", c]
    return out


def _cost_note(run: BenchRun) -> str:
    """The 10 µs goal for an ARC with 10 parameters, against this run's harmonic-ARC rows."""
    costs = [rr.cost_us for rr in run.results
             if rr.cost_us is not None and "time harmonics 1,3,5" in rr.row.controller]
    head = ("- Cost: the controllers are plain Python. The goal is at most 10 µs per tick for an ARC "
            "with 10 parameters (half of a 50 kHz loop's 20 µs)")
    if not costs:
        return head + "; no 10-parameter row ran."
    worst = max(costs)
    verdict = "met" if worst <= 10.0 else "not met"
    return head + f": {verdict} in this run (the ARC with time harmonics 1, 3, 5: at most {worst:.1f} µs)."


def table_rows(run: BenchRun) -> list[list[str]]:
    lines = []
    for rr in run.results:
        r = rr.row
        if r.table33:
            thesis = f"{r.table33[1]} (B&J: {r.table33[0]})"
            meas, true = _t33(rr.measured), _t33(rr.true)
        else:
            thesis = " / ".join(_f(v) for v in r.thesis) if any(v is not None for v in r.thesis) else "–"
            meas, true = _indices(rr.measured), _indices(rr.true)
        if rr.error:
            meas, true = f"failed: {rr.error[:60]}", "–"
        lines.append([r.case, r.controller, thesis, meas, true, _f(rr.cost_us, ".1f")])
    return lines


HEADER = ["case", "controller", "thesis", "ours, measured", "ours, true position", "µs/tick"]


def format_table(run: BenchRun) -> str:
    rows = [HEADER] + table_rows(run)
    w = [max(len(r[i]) for r in rows) for i in range(len(HEADER))]
    out = [" | ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    out.insert(1, "-+-".join("-" * x for x in w))
    return "\n".join(out)


def markdown(run: BenchRun) -> str:
    o = run.opts
    lines = [
        "# Tracking results on the twin beside the thesis",
        "",
        "Produced by `piezo-hil bench` (the same code as `scripts/bench_tracking.py`): one run, on the "
        "emulated twin (`twin://`), every row from a full-loop initialisation "
        f"(0 → 10 → -2 V at {o.init_rate_v_per_s:g} V/s, {o.hold_s:g} s hold, then 1 s at the start input), "
        f"at the thesis's rates, {o.periods:g} periods per sine row, seed {o.seed}.",
        "",
        "Errors e_M / L2[e] / e_F in nm (§3.4.3: max |e|, RMS, max |e| over the last two periods); Table 3.3 "
        "rows give max error in % of the range / MSE in µm², and the thesis column shows its ARC + Dahl "
        "feedforward figures with Bashash & Jalili's (B&J) beside them. *measured* is what the sensor "
        "reports (what the thesis reports); *true position* is the twin's noise-free displacement, which "
        "no bench has. µs/tick: the controller's `step` alone, replayed in this process over the run's "
        "samples (a shared 2-core machine: noisy).",
        "",
        "| " + " | ".join(HEADER) + " |",
        "|" + "|".join("---" for _ in HEADER) + "|",
    ]
    for r in table_rows(run):
        lines.append("| " + " | ".join(c.replace("|", "/") for c in r) + " |")
    lines += [""] + floor_lines(run)
    if run.model is not None:
        p = run.model
        lines += ["", f"Identified Dahl model of the twin: k = {p.k:.4g} µm/V, σ = {p.sigma:.4g} 1/µm, "
                      f"h = {', '.join(f'{h:.3g}' for h in p.h)}."]
    lines += ["", f"Whole run: {run.wall_s:.0f} s wall.", "", "Notes:", "",
              "- The measured position lags the true one by the sensor and sampling delay (about 1e-4 s, "
              "§3.2.2). A controller that tracks the measured position closely (the ARC rows) leaves the "
              "true position that much ahead: on a 2.4 µm, 100 Hz sine, 2π·100 Hz·1.2 µm·1e-4 s ≈ 75 nm. "
              "One that lags (PID) is partly made up for by it. The thesis could only report the "
              "measured figures.",
              "- Settings. 'thesis's settings' rows use the thesis's printed θ̂(0) and gains, chosen for its "
              "stage (k_u 0.7-1.2 µm/V); they are kept for reference. 'identified θ̂(0)' rows start from "
              "θ̂1..θ̂3(0) = 1/(b0 k_u), 1/(τ b0 k_u), 1/(τ b0) of the identified step (§3.2.2) and the loop's "
              "k_u (§3.3.1), with θ̂4(0) at rest where the stage starts: the configuration a tracking run "
              f"loads. The 'twin-tuned' harmonic row (k {TWIN_HARMONICS.k:g}, harmonics 1..9, each adapted on "
              "its basis turned by the identified phase ψ_n of the path from v to e) is explained in "
              "docs/control.md.",
              *([n] if (n := floor_note(run)) else []),
              "- PID at 10 kHz has no notch: the 5.6 kHz resonance is above the Nyquist frequency.",
              _cost_note(run),
              "- Table 3.3's MSE figures are as the thesis prints them (µm²): Bashash & Jalili's are about "
              "three orders of magnitude above the thesis's own, although their max errors are alike."]
    return "\n".join(lines) + "\n"
