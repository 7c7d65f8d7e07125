"""From the validated configuration to the objects a tracking run uses: trajectory and controller.

    traj = build_trajectory(cfg)                          # [trajectory]
    ctrl = build_controller(cfg, traj, params, ident)     # [controller]; params: the identified Dahl
                                                          # model; ident: the identified dynamics

With an :class:`~piezo_hil.identification.dynamics.Identification` (the §3.2.2 step fit and k_u of
the loop, saved by the dynamics identification) the ARC family starts from the identified θ̂(0)
instead of the thesis's (when the configuration leaves θ̂(0) at the thesis's values) with θ̂4(0) at
rest, ``arc_dahl`` drives its model at g_d = H⁻¹ y_d through the inverse of the identified step
dynamics (``StageDynamicsInverse``, docs/control.md) instead of at y_d, and ``arc_harmonic_time``
adapts each harmonic on its basis turned by ψ_n (``harmonic_adapt_phases``; controller.harmonic_phase).

``trajectory.amplitude_um`` is half the peak-to-peak span (a sine spans 2·amplitude), and the
trajectory starts at 0: tracking anchors it at the stage's measured start position plus
``trajectory.offset_um``.
"""

from __future__ import annotations

from typing import Any

from piezo_hil.config import Config, thesis_defaults
from piezo_hil.control.arc import ARC, ARCConfig, ARCFeedforward, DisturbanceFeedforward, StageDynamicsInverse
from piezo_hil.control.harmonic import DisplacementHarmonics, TimeHarmonics, harmonic_adapt_phases
from piezo_hil.control.pid import PID, Notch, PIDConfig
from piezo_hil.control.smc import SlidingModeFF, SMCConfig
from piezo_hil.errors import ConfigError, DataError
from piezo_hil.identification.dynamics import Identification, with_identified_theta0
from piezo_hil.models.dahl import DahlModel, DahlParams
from piezo_hil.trajectories import PseudoTriangle, Sine, Square, Trajectory, from_file, table_3_2


def build_trajectory(cfg: Config) -> Trajectory:
    t = cfg.trajectory
    if t.kind == "sine":
        return Sine(2.0 * t.amplitude_um, t.frequency_hz)
    if t.kind == "profile":
        return table_3_2(t.profile)
    if t.kind == "pseudo_triangle":
        # amplitude is half the whole span; the constant-velocity part is span·f_cv/(1 + ...)
        tri = PseudoTriangle(1.0, t.frequency_hz, t.constant_velocity_fraction)
        return PseudoTriangle(2.0 * t.amplitude_um / tri.span_um, t.frequency_hz, t.constant_velocity_fraction)
    if t.kind == "square":
        return Square(0.0, 2.0 * t.amplitude_um, 1.0 / t.frequency_hz)
    if t.kind == "file":
        if not t.file:
            raise ConfigError("config key 'trajectory.file': needs a CSV path when trajectory.kind = \"file\"")
        return from_file(t.file)
    raise ConfigError(f"config key 'trajectory.kind': {t.kind!r} is not a trajectory kind")


def trajectory_span_um(traj: Trajectory) -> float:
    """Peak-to-peak span of a trajectory (µm)."""
    span = getattr(traj, "span_um", None)
    if span:
        return float(span)
    import numpy as np
    T = traj.period_s or 1.0
    y, _yd, _ydd = traj.evaluate(np.linspace(0.0, T, 2001))
    return float(np.ptp(y))


def arc_config(cfg: Config, traj: Trajectory | None = None, params: DahlParams | None = None,
               ident: Identification | None = None) -> ARCConfig:
    """The ARC settings of [controller]. Three settings follow the case when left at the thesis's
    values (as the benchmark does, docs/results.md):

    * Γ: the thesis's is for its 2.4 µm span and the regressor grows with the span, so for a
      larger span the first three entries are scaled by (2.4/span)²;
    * arc_dahl's θ bounds: with the hysteresis fed forward the slope the ARC sees is the model's
      k, so the bounds are derived from ku = (0.7, 1.2)·k the way §3.4.1 derives them;
    * θ̂1..θ̂3(0), given the identified step in ``ident``: 1/(b0 ku), 1/(τ b0 ku), 1/(τ b0) with
      b0, τ from the step and ku the identified loop slope (for arc_dahl the model's k, the slope
      left once the hysteresis is fed forward), clamped to the bounds.
    """
    c = cfg.controller
    assert c.k is not None and c.epsilon is not None and c.d_max is not None
    th0, lo, hi, gamma = (tuple(c.theta0 or ()), tuple(c.theta_min or ()), tuple(c.theta_max or ()),
                          tuple(c.gamma or ()))
    d = thesis_defaults(c.type, c.harmonics)
    if c.type == "arc_dahl" and params is not None and list(lo) == d.get("theta_min") \
            and list(hi) == d.get("theta_max"):
        from piezo_hil.identification.dynamics import PhysicalRanges, arc_config_from_ranges
        r = arc_config_from_ranges(PhysicalRanges(ku=(0.7 * params.k, 1.2 * params.k), offset=1.0))
        lo, hi = r.theta_min, r.theta_max
        th0 = tuple(min(max(t, a), b) for t, a, b in zip(th0, lo, hi))
    ku = None
    if ident is not None and ident.step is not None and list(c.theta0 or ()) == d.get("theta0"):
        ku = params.k if c.type == "arc_dahl" and params is not None else ident.ku_um_per_v
    if traj is not None and list(gamma) == d.get("gamma"):
        span = trajectory_span_um(traj)
        if span > 2.4:
            s = (2.4 / span) ** 2
            gamma = (gamma[0] * s, gamma[1] * s, gamma[2] * s) + gamma[3:]
    out = ARCConfig(theta0=th0, theta_min=lo, theta_max=hi, gamma=gamma, k=c.k, eps=c.epsilon,
                    d_max=c.d_max, u_min_v=cfg.stage.u_min_v, u_max_v=cfg.stage.u_max_v)
    if ku is not None and ident is not None and ident.step is not None:
        # identified θ̂1..θ̂3(0), and θ̂4(0) at rest where the stage starts (docs/control.md): with
        # θ̂4(0) = 0 the design model rests at y = (θ̂3/θ̂2) u, which the sensor's zero need not be
        out = with_identified_theta0(out, ident.step, ku).with_(theta4_at_rest=True)
    return out


def _fundamental_hz(cfg: Config, traj: Trajectory) -> float:
    if traj.period_s:
        return 1.0 / traj.period_s
    return cfg.trajectory.frequency_hz


class _NoFeedforward:
    """Stands in for the model when only the controller's names are wanted."""

    def step(self, y_um: float) -> float:
        return 0.0


def build_controller(cfg: Config, traj: Trajectory, params: DahlParams | None = None,
                     ident: Identification | None = None) -> Any:
    """The controller of ``controller.type``, with the thesis's settings unless overridden, and the
    identified θ̂(0) and dynamics inverse when ``ident`` carries them (module docstring)."""
    c = cfg.controller
    s = cfg.stage
    if c.type == "arc":
        return ARC(arc_config(cfg, traj, ident=ident))
    if c.type == "arc_dahl":
        if params is None:
            raise DataError("controller arc_dahl needs the identified hysteresis model: run `piezo-hil identify`")
        model = DahlModel(params)
        model.reset_initialised()        # the state a full-loop initialisation leaves (§2.2.3)
        dyn = None if ident is None or ident.step is None else StageDynamicsInverse.from_step_fit(ident.step)
        return ARCFeedforward(arc_config(cfg, traj, params, ident), DisturbanceFeedforward.from_dahl(model),
                              dynamics=dyn)
    if c.type == "arc_harmonic_time":
        acfg = arc_config(cfg, traj, ident=ident)
        f0 = _fundamental_hz(cfg, traj)
        hs = tuple(c.harmonics or ())
        psi = None
        if c.harmonic_phase == "identified" and ident is not None and ident.step is not None \
                and ident.ku_um_per_v is not None:
            from piezo_hil.config import servo_rate_hz
            psi = harmonic_adapt_phases(f0, hs, acfg, ident.step, ident.ku_um_per_v, servo_rate_hz(cfg))
        return ARC(acfg, TimeHarmonics(f0, hs, psi))
    if c.type == "arc_harmonic_disp":
        span = getattr(traj, "span_um", None) or 2.0 * cfg.trajectory.amplitude_um
        period = c.displacement_period_um or 2.0 * span
        return ARC(arc_config(cfg, traj, ident=ident), DisplacementHarmonics(period, tuple(c.harmonics or ())))
    if c.type == "pid":
        p = c.pid
        notches = (Notch(p.notch_hz, 2.0 * p.notch_zeta * p.notch_hz),) if p.notch_hz > 0 else ()
        return PID(PIDConfig(kp=p.kp, ki=p.ki, kd=p.kd, notches=notches, u_min_v=s.u_min_v, u_max_v=s.u_max_v))
    if c.type == "smc":
        m = c.smc
        ff = None
        if m.inverse == "dahl" and params is not None:
            model = DahlModel(params)
            model.reset_initialised()
            ff = model
        return SlidingModeFF(SMCConfig(g_um_per_v=m.g_um_per_v, lam=m.lam, kappa=m.kappa, eta=m.eta,
                                       phi_um=m.boundary_um, u_min_v=s.u_min_v, u_max_v=s.u_max_v), ff)
    raise ConfigError(f"config key 'controller.type': {c.type!r} is not a controller")


def controller_names(cfg: Config) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(term_names, theta_names) of the configured controller, for the recording's layout."""
    try:
        traj = build_trajectory(cfg)
    except Exception:  # noqa: BLE001 - names only; the job reports a bad trajectory itself
        traj = Sine(1.0, 100.0)
    if cfg.controller.type == "arc_dahl":
        ctrl: Any = ARCFeedforward(arc_config(cfg), _NoFeedforward())
    else:
        ctrl = build_controller(cfg, traj, None)
    return tuple(ctrl.term_names), tuple(ctrl.theta_names)
