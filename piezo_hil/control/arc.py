"""Adaptive robust control of a piezo stage (thesis §3.3), and its feedforward variant (§3.5).

Design model (eq. 3.5-3.6), with x1 = y (µm), x2 = u (V) and the virtual input v = u̇ (V/s):

    theta1 ẋ1 = -theta2 x1 + theta3 x2 + theta4 + Delta + v,      ẋ2 = v,

    theta1 = 1/(b0 ku), theta2 = 1/(tau b0 ku), theta3 = 1/(tau b0), theta4 = d_n.

Control law (eq. 3.12, 3.14) with e = y - y_d and regressor phi = [-ẏd, -x1, x2, 1] (eq. 3.11):

    v = va + vs1 + vs2,   va = -phiᵀ theta_hat,   vs1 = -k e,   vs2 = -h² e / (4 eps),
    h = ||theta_max - theta_min|| ||phi|| + d_max,

adaptation (eq. 3.8, 3.15):  d theta_hat/dt = Proj(Gamma phi e).

Everything is integrated by forward difference, as on the thesis's board: the output
of ``step`` is x2 after one step, the input to apply until the next sample.

Extra regressor entries (harmonic basis functions of chapter 4) come from a
:class:`Basis`; their parameters follow the four of chapter 3.

Output limits: u is clamped to [u_min_v, u_max_v]. While clamped with v pushing further
into the limit, the integrator holds and adaptation stops (anti-windup): the error
then says nothing about the model, only that the actuator is at its limit.

``step`` is plain scalar Python on short lists (no numpy): it runs at 50 kHz.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

from piezo_hil.control.base import LoggedTerms
from piezo_hil.errors import ConfigError

BASE_THETA_NAMES: tuple[str, ...] = ("theta1", "theta2", "theta3", "theta4")


class Ref(NamedTuple):
    """Desired state at one tick: y_d (µm), ẏ_d (µm/s), ÿ_d (µm/s²)."""

    yd_um: float
    yd_dot_um_s: float = 0.0
    yd_ddot_um_s2: float = 0.0


@dataclass(frozen=True)
class ARCConfig:
    """Settings of the ARC of §3.3 (units: µm, V, s; theta as defined in eq. 3.5).

    ``theta0``, ``theta_min``, ``theta_max`` and ``gamma`` have one entry per parameter:
    the four of chapter 3 followed by any basis-function amplitudes.
    """

    theta0: tuple[float, ...]
    theta_min: tuple[float, ...]
    theta_max: tuple[float, ...]
    gamma: tuple[float, ...]
    k: float
    eps: float
    d_max: float
    u_min_v: float = -2.0
    u_max_v: float = 10.0
    # start theta4 where the design model (eq. 3.5) is at rest at the start point:
    # theta4(0) = theta2(0) y0 - theta3(0) u0, clamped to its bounds (see ARC.reset)
    theta4_at_rest: bool = False

    def __post_init__(self) -> None:
        n = len(self.theta0)
        for name in ("theta_min", "theta_max", "gamma"):
            if len(getattr(self, name)) != n:
                raise ConfigError(f"ARC config: {name} has {len(getattr(self, name))} entries, "
                                  f"theta0 has {n}")
        if n < 4:
            raise ConfigError(f"ARC config: needs at least the 4 parameters of eq. 3.5, got {n}")
        for i, (lo, t0, hi) in enumerate(zip(self.theta_min, self.theta0, self.theta_max)):
            if not (lo < hi):
                raise ConfigError(f"ARC config: theta_min[{i}]={lo} is not below theta_max[{i}]={hi}")
            if not (lo <= t0 <= hi):
                raise ConfigError(f"ARC config: theta0[{i}]={t0} is outside [{lo}, {hi}]")
        if self.theta_min[0] <= 0.0 or self.theta_min[2] <= 0.0:
            raise ConfigError("ARC config: theta1 and theta3 must be bounded away from 0 "
                              f"(theta_min[0]={self.theta_min[0]}, theta_min[2]={self.theta_min[2]})")
        for i, g in enumerate(self.gamma):
            if not g >= 0.0:
                raise ConfigError(f"ARC config: gamma[{i}]={g} must be >= 0")
        for name in ("k", "eps"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"ARC config: {name}={getattr(self, name)} must be > 0")
        if not self.d_max >= 0.0:
            raise ConfigError(f"ARC config: d_max={self.d_max} must be >= 0")
        if not isinstance(self.theta4_at_rest, bool):
            raise ConfigError(f"ARC config: theta4_at_rest={self.theta4_at_rest!r} must be true or false")
        if not self.u_min_v < self.u_max_v:
            raise ConfigError(f"ARC config: u_min_v={self.u_min_v} must be below u_max_v={self.u_max_v}")

    @property
    def n_params(self) -> int:
        return len(self.theta0)

    @staticmethod
    def thesis_ch3(u_min_v: float = -2.0, u_max_v: float = 10.0) -> ARCConfig:
        """The settings of §3.4.1 (50 kHz)."""
        return ARCConfig(theta0=(1.6, 600.0, 600.0, 0.0),
                         theta_min=(0.9, 180.0, 220.0, -600.0),
                         theta_max=(2.4, 2400.0, 1670.0, 600.0),
                         gamma=(8.0, 8e5, 8e5, 1e6),
                         k=7000.0, eps=8e10, d_max=1200.0, u_min_v=u_min_v, u_max_v=u_max_v)

    @staticmethod
    def thesis_ch4(harmonics: Sequence[int] = (1, 3, 5), u_min_v: float = -2.0,
                   u_max_v: float = 10.0) -> ARCConfig:
        """The settings of §4.5.1 (10 kHz): offset and harmonic amplitudes within ±500,
        the last two (the highest harmonic's pair) within ±50 as in the thesis."""
        m = len(harmonics)
        bounds = [500.0] * (2 * m)
        if m >= 2:
            bounds[-2:] = [50.0, 50.0]
        return ARCConfig(theta0=(1.6, 600.0, 600.0, 0.0) + (0.0,) * (2 * m),
                         theta_min=(0.9, 180.0, 220.0, -500.0) + tuple(-b for b in bounds),
                         theta_max=(2.4, 2400.0, 1670.0, 500.0) + tuple(bounds),
                         gamma=(8.0, 8e5, 8e5, 2e6) + (2e6,) * (2 * m),
                         k=8000.0, eps=1e10, d_max=500.0, u_min_v=u_min_v, u_max_v=u_max_v)

    def with_(self, **changes: object) -> ARCConfig:
        """A copy with some fields changed (validated again)."""
        d = {f: getattr(self, f) for f in self.__dataclass_fields__}
        d.update(changes)
        return ARCConfig(**d)  # type: ignore[arg-type]


@runtime_checkable
class Basis(Protocol):
    """Extra regressor entries appended after [-ẏd, -x1, x2, 1] (chapter 4)."""

    names: tuple[str, ...]

    def reset(self) -> None: ...

    def values(self, yd_um: float, yd_dot_um_s: float, dt_s: float) -> Sequence[float]:
        """This tick's basis values; called once per step, then advances by dt_s."""
        ...


TERM_NAMES: tuple[str, ...] = ("e", "va", "vs1", "vs2", "v", "h", "u", "sat")


class ARC(LoggedTerms):
    """The ARC of §3.3 (optionally with extra basis functions, chapter 4)."""

    term_names: tuple[str, ...] = TERM_NAMES

    def __init__(self, cfg: ARCConfig, basis: Basis | None = None) -> None:
        n_extra = len(basis.names) if basis is not None else 0
        if cfg.n_params != 4 + n_extra:
            raise ConfigError(f"ARC: config has {cfg.n_params} parameters, the regressor has "
                              f"{4 + n_extra} (4 + {n_extra} basis functions)")
        self.cfg = cfg
        self.basis = basis
        self.theta_names: tuple[str, ...] = BASE_THETA_NAMES + (basis.names if basis else ())
        self._lo = list(cfg.theta_min)
        self._hi = list(cfg.theta_max)
        self._gamma = list(cfg.gamma)
        # ||theta_max - theta_min|| of eq. 3.14, fixed by the bounds
        self._dtheta_norm = math.sqrt(sum((b - a) ** 2 for a, b in zip(cfg.theta_min, cfg.theta_max)))
        self._k = cfg.k
        self._inv4eps = 1.0 / (4.0 * cfg.eps)
        self._dmax = cfg.d_max
        self._umin = cfg.u_min_v
        self._umax = cfg.u_max_v
        self._th: list[float] = list(cfg.theta0)
        self._x2 = 0.0
        self._last: tuple[float, ...] = (0.0,) * len(TERM_NAMES)
        self.saturated = False

    def set_gains(self, k: float | None = None, eps: float | None = None, d_max: float | None = None,
                  gamma: Sequence[float] | None = None) -> None:
        """Change the feedback gains live (between ticks); the bounds θmin/θmax stay as they are."""
        self.cfg = self.cfg.with_(**{n: v for n, v in (("k", k), ("eps", eps), ("d_max", d_max),
                                                         ("gamma", None if gamma is None else tuple(gamma)))
                                     if v is not None})
        self._k = self.cfg.k
        self._inv4eps = 1.0 / (4.0 * self.cfg.eps)
        self._dmax = self.cfg.d_max
        self._gamma = list(self.cfg.gamma)

    # --- lifecycle --------------------------------------------------------
    def reset(self, y0_um: float, u0_v: float) -> None:
        """Start from the stage's current position and the input now applied."""
        self._th = list(self.cfg.theta0)
        self._x2 = min(max(float(u0_v), self._umin), self._umax)
        if self.basis is not None:
            self.basis.reset()
        self.saturated = False
        self._last = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, self._x2, 0.0)
        self._offset_at_rest(y0_um)

    def _offset_at_rest(self, y0_um: float) -> None:
        """With ``cfg.theta4_at_rest``: θ̂4(0) so that -θ̂2 y0 + θ̂3 x2(0) + θ̂4 = 0, i.e. the
        design model at rest where the stage is. θ̂(0) is otherwise arbitrary (§3.4.1); θ̂4 = 0
        is at rest only if the stage sits at y = (θ̂3/θ̂2) u, which the sensor's zero need not be."""
        if self.cfg.theta4_at_rest:
            t4 = self._th[1] * float(y0_um) - self._th[2] * self._x2
            self._th[3] = min(max(t4, self._lo[3]), self._hi[3])

    # --- one tick ---------------------------------------------------------
    def step(self, y_um: float, ref: Sequence[float], dt_s: float) -> float:
        """One control tick: measurement y (µm), ref = (y_d, ẏ_d, ...), dt (s) -> u (V)."""
        return self._step(y_um, ref[0], ref[1], dt_s, 0.0)

    def _step(self, y: float, yd: float, yd_dot: float, dt: float, u_off: float) -> float:
        th = self._th
        x2 = self._x2
        e = y - yd
        # regressor phi = [-ẏd, -x1, x2, 1, basis...]  (eq. 3.11)
        p0 = -yd_dot
        p1 = -y
        va = -(p0 * th[0] + p1 * th[1] + x2 * th[2] + th[3])   # eq. 3.12
        nphi2 = p0 * p0 + p1 * p1 + x2 * x2 + 1.0
        basis = self.basis
        if basis is not None:
            ext = basis.values(yd, yd_dot, dt)
            i = 4
            for b in ext:
                va -= b * th[i]
                nphi2 += b * b
                i += 1
        h = self._dtheta_norm * math.sqrt(nphi2) + self._dmax   # h of eq. 3.14
        vs1 = -self._k * e
        vs2 = -h * h * e * self._inv4eps
        v = va + vs1 + vs2
        # integrate u (forward difference) with clamping; anti-windup
        u_new = x2 + v * dt
        lo = self._umin - u_off
        hi = self._umax - u_off
        sat = 0.0
        if u_new > hi:
            u_new = hi
            sat = 1.0
        elif u_new < lo:
            u_new = lo
            sat = -1.0
        self._x2 = u_new
        self.saturated = sat != 0.0
        # adaptation d theta/dt = Proj(Gamma phi e) (eq. 3.8, 3.15), one forward-difference
        # step clamped to the bounds (eq. 3.9, see projection.project_step); stopped while v
        # pushes into an output limit (anti-windup)
        if not ((sat > 0.0 and v > 0.0) or (sat < 0.0 and v < 0.0)):
            g = self._gamma
            lo_t = self._lo
            hi_t = self._hi
            ge = e * dt
            if basis is None:
                phi: Sequence[float] = (p0, p1, x2, 1.0)
            else:
                ad = getattr(basis, "adapt", None)   # a basis may adapt on its own regressor
                phi = (p0, p1, x2, 1.0, *(ext if ad is None else ad))
            for i, p in enumerate(phi):
                r = g[i] * p * ge
                t = th[i]
                if r > 0.0:
                    if t < hi_t[i]:
                        t += r
                        th[i] = t if t < hi_t[i] else hi_t[i]
                elif r < 0.0:
                    if t > lo_t[i]:
                        t += r
                        th[i] = t if t > lo_t[i] else lo_t[i]
        u_out = u_new + u_off
        self._last = (e, va, vs1, vs2, v, h, u_out, sat)
        return u_out

    # --- logging ----------------------------------------------------------
    @property
    def theta(self) -> tuple[float, ...]:
        """Current estimate theta_hat, in ``theta_names`` order."""
        return tuple(self._th)

    @property
    def u_v(self) -> float:
        """The ARC's own integrator state x2 (V)."""
        return self._x2


@runtime_checkable
class HysteresisFeedforward(Protocol):
    """A hysteresis model stepped along the desired trajectory: y_d (µm) -> u_ff (V).

    The extended Dahl model of chapter 2 satisfies it through :class:`DisturbanceFeedforward`.
    """

    def step(self, y_um: float) -> float: ...


class DisturbanceFeedforward:
    """The hysteresis part of a feedforward model, as a disturbance to cancel (fig. 3.11).

    ``model.step(y)`` gives the full inverse u(y) = y/k + u_h(y); the ARC already
    carries the linear part through theta, so by default the ``y/k_lin`` slope is
    removed and only the hysteretic disturbance u_h (and offset) is fed forward.
    With ``k_lin=None`` the full model output is used.
    """

    def __init__(self, model: HysteresisFeedforward, k_lin: float | None = None,
                 offset_v: float = 0.0) -> None:
        self.model = model
        self._inv_k = 0.0 if k_lin is None else 1.0 / k_lin
        self._off = float(offset_v)
        self._model_step = model.step

    @classmethod
    def from_dahl(cls, model: HysteresisFeedforward) -> DisturbanceFeedforward:
        """For the extended Dahl model (u = u0 + (y - y0)/k + u_h): feeds forward u_h only."""
        p = model.params  # type: ignore[attr-defined]
        return cls(model, k_lin=p.k, offset_v=p.u0 - p.y0 / p.k)

    def step(self, y_um: float) -> float:
        return self._model_step(y_um) - y_um * self._inv_k - self._off


FF_TERM_NAMES: tuple[str, ...] = TERM_NAMES + ("u_ff", "x2")


class StageDynamicsInverse:
    """The hysteresis output g_d that produces y_d through the stage's identified dynamics.

    The hysteresis acts on g_t(u) *before* the domain-switching dynamics (eq. 3.1), so the
    friction to feed forward is the model's at g_d, not at y_d. With the §3.2.2 step fit
    y/g = e^{-td s} [a/(1 + τ1 s) + (1 - a)/(1 + τ2 s)] (delay td; measured position):

        g_d = (1 + td s)(1 + τ1 s)(1 + τ2 s) / (1 + c s) · y_d,   c = a τ2 + (1 - a) τ1,

    with the delay inverted to first order and the third-order term dropped: the numerator
    is y_d + (td + τ1 + τ2) ẏ_d + (τ1 τ2 + td (τ1 + τ2)) ÿ_d, which the trajectory filter
    gives exactly, and 1/(1 + c s) is a first-order lag integrated exactly for a held input.
    ``StageDynamicsInverse(delay_s=T)`` alone is a pure lead, g_d = y_d + T ẏ_d.
    """

    def __init__(self, fast_fraction: float = 1.0, tau1_s: float = 0.0, tau2_s: float = 0.0,
                 delay_s: float = 0.0) -> None:
        for name, v in (("tau1_s", tau1_s), ("tau2_s", tau2_s), ("delay_s", delay_s)):
            if not (v >= 0.0 and math.isfinite(v)):
                raise ConfigError(f"StageDynamicsInverse: {name}={v} must be a finite time >= 0 s")
        if not 0.0 <= fast_fraction <= 1.0:
            raise ConfigError(f"StageDynamicsInverse: fast_fraction={fast_fraction} must lie in [0, 1]")
        a, t1, t2, td = float(fast_fraction), float(tau1_s), float(tau2_s), float(delay_s)
        self.c1 = td + t1 + t2
        self.c2 = t1 * t2 + td * (t1 + t2)
        self.c_s = a * t2 + (1.0 - a) * t1
        self._g = 0.0
        self._n = 0.0
        self._dt = -1.0
        self._decay = 0.0

    @classmethod
    def from_step_fit(cls, fit: object) -> StageDynamicsInverse:
        """From an identified step (``identification.dynamics.StepFit``)."""
        return cls(fit.fast_fraction, fit.tau1_s, fit.tau2_s, fit.delay_s)  # type: ignore[attr-defined]

    def reset(self, y0_um: float) -> None:
        """At rest at y0: g_d = y0."""
        self._g = float(y0_um)
        self._n = float(y0_um)

    def step(self, yd: float, yd_dot: float, yd_ddot: float, dt_s: float) -> float:
        n = yd + self.c1 * yd_dot + self.c2 * yd_ddot
        if self.c_s <= 0.0:
            self._g = n
            return n
        if dt_s != self._dt:
            self._dt = dt_s
            self._decay = math.exp(-dt_s / self.c_s)
        # first-order lag, exact for the numerator held over the step
        self._g = n + (self._g - n) * self._decay
        return self._g


class ARCFeedforward(ARC):
    """ARC + hysteresis disturbance feedforward (§3.5, fig. 3.11): u = x2 + u_ff.

    The feedforward is computed from the desired trajectory, outside the feedback
    loop; the ARC's regressor keeps its own integrator state x2. The limits apply to
    the total u: x2 is clamped to [u_min - u_ff, u_max - u_ff].

    Without ``dynamics`` the model is driven by y_d itself (u_ff = u_h(y_d)). With a
    :class:`StageDynamicsInverse` it is driven by g_d, the hysteresis output that gives y_d
    through the stage's dynamics (eq. 3.1: the hysteresis acts before them); the reference
    passed to ``step`` must then carry ÿ_d (the trajectory filter's Ref does).
    """

    term_names = FF_TERM_NAMES

    def __init__(self, cfg: ARCConfig, feedforward: HysteresisFeedforward,
                 basis: Basis | None = None, dynamics: StageDynamicsInverse | None = None) -> None:
        super().__init__(cfg, basis)
        self.feedforward = feedforward
        self.dynamics = dynamics
        self._ff_step = feedforward.step
        self._uff = 0.0

    def reset(self, y0_um: float, u0_v: float) -> None:
        """``u0_v`` is the total input now applied; the feedforward is evaluated at y0."""
        if self.dynamics is not None:
            self.dynamics.reset(y0_um)
        self._uff = self._ff_step(y0_um)
        super().reset(y0_um, u0_v - self._uff)
        self._x2 = float(u0_v) - self._uff
        self._offset_at_rest(y0_um)
        self._last = self._last + (self._uff, self._x2)

    def step(self, y_um: float, ref: Sequence[float], dt_s: float) -> float:
        yd = ref[0]
        dyn = self.dynamics
        uff = self._ff_step(yd if dyn is None else dyn.step(yd, ref[1], ref[2], dt_s))   # at g_d
        self._uff = uff
        u = self._step(y_um, yd, ref[1], dt_s, uff)
        self._last = self._last + (uff, self._x2)
        return u
