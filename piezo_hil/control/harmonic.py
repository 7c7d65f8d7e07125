"""ARC with harmonic basis functions (thesis chapter 4).

The lumped hysteretic term of eq. 4.4 is approximated by a finite Fourier series
(eq. 4.5) - of time, Phi_d = [1, cos nωt, sin nωt, ...] (§4.3) - or of the absolute
displacement s(t) = ∫|ẏd| dt (eq. 4.25, §4.6). The constant term is the fourth
parameter theta4 the chapter-3 regressor already has; these bases add the cos/sin
pairs, so theta = [theta1, theta2, theta3, A0/2, A_n1, B_n1, A_n2, B_n2, ...].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from piezo_hil.control.arc import ARC, ARCConfig
from piezo_hil.errors import ConfigError

TWO_PI = 2.0 * math.pi


def _check_harmonics(harmonics: Sequence[int]) -> tuple[int, ...]:
    hs = tuple(int(n) for n in harmonics)
    if not hs or any(n < 1 for n in hs) or len(set(hs)) != len(hs):
        raise ConfigError(f"harmonics must be distinct positive integers, got {list(harmonics)}")
    return hs


class _Harmonics:
    """cos(n φ), sin(n φ) for the configured n, with a phase φ that a subclass advances.

    φ starts at 0 on ``reset`` and is kept wrapped to [0, 2π) so that long runs keep full
    precision. ``values`` returns this tick's basis, then advances φ by ``_dphase``.
    """

    names: tuple[str, ...]

    def __init__(self, harmonics: Sequence[int], adapt_phase_rad: Sequence[float] | None = None) -> None:
        self.harmonics = _check_harmonics(harmonics)
        self._phase = 0.0
        self.adapt_phase_rad: tuple[float, ...] | None = None
        self.adapt: list[float] | None = None       # this tick's adaptation regressor (None: the basis itself)
        if adapt_phase_rad is not None:
            ph = tuple(float(x) for x in adapt_phase_rad)
            if len(ph) != len(self.harmonics) or not all(math.isfinite(x) for x in ph):
                raise ConfigError(f"adapt_phase_rad needs one finite phase per harmonic {list(self.harmonics)}, "
                                  f"got {list(adapt_phase_rad)}")
            self.adapt_phase_rad = ph
            self.adapt = [0.0] * (2 * len(ph))

    def reset(self) -> None:
        self._phase = 0.0

    def _dphase(self, yd_dot_um_s: float, dt_s: float) -> float:
        raise NotImplementedError

    def values(self, yd_um: float, yd_dot_um_s: float, dt_s: float) -> list[float]:
        ph = self._phase
        out: list[float] = []
        for n in self.harmonics:
            a = n * ph
            out.append(math.cos(a))
            out.append(math.sin(a))
        lead = self.adapt_phase_rad
        if lead is not None:
            ad = self.adapt
            for i, (n, p) in enumerate(zip(self.harmonics, lead)):
                a = n * ph + p
                ad[2 * i] = math.cos(a)            # type: ignore[index]
                ad[2 * i + 1] = math.sin(a)        # type: ignore[index]
        ph += self._dphase(yd_dot_um_s, dt_s)
        if ph >= TWO_PI:
            ph -= TWO_PI
        self._phase = ph
        return out


class TimeHarmonics(_Harmonics):
    """cos(n ω t), sin(n ω t) for the configured n (default 1, 3, 5; §4.5.1); t from ``reset``.

    ``adapt_phase_rad`` (one per harmonic, default none: the thesis's eq. 3.15) adapts the pair of
    harmonic n on the basis turned by that phase, cos(n ω t + ψ_n), sin(n ω t + ψ_n), while the
    control keeps cos(n ω t), sin(n ω t). Each adapted pair is a resonator at n ω in the loop
    (docs/control.md); it converges only while the phase of the path from v to e at n ω stays
    within ±90° of what the adaptation assumes, which the stage's lag and the closed loop break near
    and above the crossover. ψ_n = that phase (from the identified dynamics,
    :func:`harmonic_adapt_phases`) keeps each resonator's own loop at 0° whatever its frequency.
    """

    def __init__(self, freq_hz: float, harmonics: Sequence[int] = (1, 3, 5),
                 adapt_phase_rad: Sequence[float] | None = None) -> None:
        if not freq_hz > 0.0:
            raise ConfigError(f"TimeHarmonics: freq_hz={freq_hz} must be > 0")
        super().__init__(harmonics, adapt_phase_rad)
        self.freq_hz = float(freq_hz)
        self.names = tuple(f"{ab}{n}" for n in self.harmonics for ab in ("A", "B"))
        self._w = TWO_PI * self.freq_hz

    def _dphase(self, yd_dot_um_s: float, dt_s: float) -> float:
        return self._w * dt_s                          # t += dt


class DisplacementHarmonics(_Harmonics):
    """cos(n ω_s s), sin(n ω_s s) with s(t) = ∫|ẏd| dt the absolute displacement (§4.6).

    ``period_um`` is the period in s: one cycle of a periodic trajectory of span L
    travels s = 2L, so for the thesis's 9 µm sine the fundamental is period_um = 18.
    """

    def __init__(self, period_um: float, harmonics: Sequence[int] = (1,)) -> None:
        if not period_um > 0.0:
            raise ConfigError(f"DisplacementHarmonics: period_um={period_um} must be > 0")
        super().__init__(harmonics)
        self.period_um = float(period_um)
        self.names = tuple(f"{ab}s{n}" for n in self.harmonics for ab in ("A", "B"))
        self._ws = TWO_PI / self.period_um

    def _dphase(self, yd_dot_um_s: float, dt_s: float) -> float:
        return self._ws * abs(yd_dot_um_s) * dt_s      # s += |ẏd| dt  (eq. 4.25)


def time_harmonic_config(harmonics: Sequence[int] = (1, 3, 5), **changes: object) -> ARCConfig:
    """Chapter 4's settings (§4.5.1) for the given harmonics, with optional overrides."""
    cfg = ARCConfig.thesis_ch4(harmonics)
    return cfg.with_(**changes) if changes else cfg


def arc_time_harmonics(freq_hz: float, harmonics: Sequence[int] = (1, 3, 5),
                       cfg: ARCConfig | None = None, adapt_phase_rad: Sequence[float] | None = None) -> ARC:
    """ARC with harmonics of time (§4.3) at the trajectory's fundamental ``freq_hz``."""
    basis = TimeHarmonics(freq_hz, harmonics, adapt_phase_rad)
    return ARC(cfg if cfg is not None else ARCConfig.thesis_ch4(basis.harmonics), basis)


def arc_displacement_harmonics(period_um: float, harmonics: Sequence[int] = (1,),
                               cfg: ARCConfig | None = None) -> ARC:
    """ARC with harmonics of absolute displacement (§4.6); by default the first only."""
    basis = DisplacementHarmonics(period_um, harmonics)
    if cfg is None:
        m = len(basis.harmonics)
        base = ARCConfig.thesis_ch4(tuple(range(1, m + 1)))
        # for a single harmonic keep its amplitude bounds at ±500 as the thesis's first pair
        cfg = base.with_(theta_min=base.theta_min[:4] + (-500.0,) * (2 * m),
                         theta_max=base.theta_max[:4] + (500.0,) * (2 * m))
    return ARC(cfg, basis)


def harmonic_adapt_phases(freq_hz: float, harmonics: Sequence[int], cfg: ARCConfig, step_fit: object,
                          ku_um_per_v: float, rate_hz: float) -> tuple[float, ...]:
    """ψ_n for :class:`TimeHarmonics`: the phase (rad) at n·freq_hz of the path from the virtual
    input v to the error e in the closed loop, from the identified dynamics.

    The stage is the §3.2.2 step fit scaled by the loop's slope, P(s) = k_u e^{-td s}
    [a/(1 + τ1 s) + (1 - a)/(1 + τ2 s)] (its delay td already holds the sampling's); the ARC around
    it is linearised at θ̂(0) as in docs/control.md: u = dt/(z - 1 + θ̂3 dt) (v_h + c(z) e) with
    c = k - θ̂2 + γ4 dt z⁻¹/(1 - z⁻¹) (θ̂4's adaptation; the harmonic resonators are left out, small
    away from their own frequency; so is vs2, h²/4ε ≪ k). Then e = P I/(1 + P I c) · v_h.
    """
    hs = _check_harmonics(harmonics)
    a, t1, t2, td = (float(getattr(step_fit, n)) for n in ("fast_fraction", "tau1_s", "tau2_s", "delay_s"))
    dt = 1.0 / float(rate_hz)
    th2, th3 = cfg.theta0[1], cfg.theta0[2]
    g4 = cfg.gamma[3]
    out = []
    for n in hs:
        w = TWO_PI * freq_hz * n
        s = 1j * w
        z = complex(math.cos(w * dt), math.sin(w * dt))
        zi = 1.0 / z
        p = ku_um_per_v * complex(math.cos(-w * td), math.sin(-w * td)) \
            * (a / (1.0 + s * t1) + (1.0 - a) / (1.0 + s * t2))
        integ = dt / (z - 1.0 + th3 * dt)
        c = cfg.k - th2 + g4 * dt * zi / (1.0 - zi)
        h = p * integ / (1.0 + p * integ * c)
        out.append(math.atan2(h.imag, h.real))
    return tuple(out)
