"""Dynamics identification (§3.2.2) and the ARC parameter bounds derived from it (§3.4.1).

- :func:`step_response`: a 2 V step from the initialised state; the first 5 ms are fitted by
  two first-order terms K (a/(τ1 s + 1) + (1 - a)/(τ2 s + 1)) after a dead time, with the
  stage resonance removed by zero-phase notch filtering first (the thesis's "after
  filtering out the resonance dynamics and accounting for time-delays").
- :func:`frequency_response`: small-amplitude stepped sines at several input offsets
  (fig. 3.4); gain and phase by least squares on sin, cos, 1 and t (drift removed).
- :func:`arc_bounds`: θmin/θmax from the physical ranges of k_u, b0, τ and the offset, as
  §3.4.1 derives them: θ1 = 1/(b0 ku), θ2 = 1/(τ b0 ku), θ3 = 1/(τ b0), |θ4| ≤ offset·θ2max;
  :func:`ranges_from_identified` places those ranges about the identified step and k_u.
- :func:`save_controller_config` / :func:`load_controller_config`: the configuration a
  tracking run loads (versioned JSON).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from piezo_hil.control.arc import ARCConfig
from piezo_hil.control.pid import Notch
from piezo_hil.errors import ConfigError, DataError
from piezo_hil.hal import Bridge, BridgeConfig
from piezo_hil.models.dahl import numpy_json_default

CONFIG_FORMAT = "piezo-hil.controller-config"
CONFIG_VERSION = 1


# --------------------------------------------------------------------- bounds (§3.4.1)
@dataclass(frozen=True)
class PhysicalRanges:
    """Ranges of the physical parameters: ku (µm/V), b0 (-), τ (s), |offset| (µm-equivalent)."""

    ku: tuple[float, float] = (0.7, 1.2)
    b0: tuple[float, float] = (0.6, 0.9)
    tau_s: tuple[float, float] = (1e-3, 5e-3)
    offset: float = 0.25

    def __post_init__(self) -> None:
        for name in ("ku", "b0", "tau_s"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo < hi:
                raise ConfigError(f"physical range {name}=({lo}, {hi}) must satisfy 0 < low < high")
        if not 0.0 < self.b0[1] < 1.0:
            raise ConfigError(f"physical range b0 upper end {self.b0[1]} must be below 1")
        if not self.offset >= 0.0:
            raise ConfigError(f"physical range offset={self.offset} must be >= 0")


def arc_bounds(r: PhysicalRanges) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """θmin, θmax of eq. 3.5 from the physical ranges (§3.4.1)."""
    (ku0, ku1), (b00, b01), (t0, t1) = r.ku, r.b0, r.tau_s
    th1 = (1.0 / (b01 * ku1), 1.0 / (b00 * ku0))
    th2 = (1.0 / (t1 * b01 * ku1), 1.0 / (t0 * b00 * ku0))
    th3 = (1.0 / (t1 * b01), 1.0 / (t0 * b00))
    th4 = r.offset * th2[1]       # offset/(ku τ b0) at its largest
    return (th1[0], th2[0], th3[0], -th4), (th1[1], th2[1], th3[1], th4)


def ranges_from_step(fit: StepFit, ku: tuple[float, float] = (0.7, 1.2),
                     offset: float = 0.25) -> PhysicalRanges:
    """Ranges around an identified step with the thesis's relative margins
    (b0 0.82 → 0.6..0.9, τ 2.36 ms → 1..5 ms): b0·(0.73, 1.10), τ·(0.42, 2.1)."""
    b0 = (max(0.05, 0.73 * fit.fast_fraction), min(0.98, 1.10 * fit.fast_fraction))
    return PhysicalRanges(ku=ku, b0=b0, tau_s=(0.42 * fit.tau2_s, 2.1 * fit.tau2_s), offset=offset)


# The thesis's ranges (§3.4.1) as margins about its identified values: k_u 0.7-1.2 µm/V about their
# middle 0.95 is ×(0.737, 1.263); b0 0.6-0.9 about the measured 0.82 is ×(0.73, 1.10); τ 1-5 ms about
# the measured 2.36 ms is ×(0.42, 2.1); the offset 0.25 µm is for a loop spanning under 2.5 µm (0.1 × span).
KU_MARGIN = (0.7 / 0.95, 1.2 / 0.95)
OFFSET_PER_SPAN = 0.25 / 2.5


def ranges_from_identified(fit: StepFit, ku_um_per_v: float, span_um: float,
                           ku_margin: tuple[float, float] = KU_MARGIN,
                           offset_per_span: float = OFFSET_PER_SPAN) -> PhysicalRanges:
    """§3.4.1's ranges placed about what was identified on this stage: k_u (the loop's chord slope,
    :func:`loop_slope`) × ``ku_margin``, b0 and τ about the step fit as :func:`ranges_from_step`, and
    the offset ``offset_per_span`` × the loop's span (µm). The thesis's ranges are its own stage's
    (k_u 0.7-1.2); a stage whose loop is steeper (the twin's 9 µm loop from -2 V: 1.5 µm/V) has its
    true θ1 = 1/(b0 k_u) below the thesis's θ1min (there :func:`with_identified_theta0` clamps θ̂1(0)
    to 0.9); these ranges hold it."""
    if not (ku_um_per_v > 0.0 and math.isfinite(ku_um_per_v)):
        raise ConfigError(f"ranges_from_identified: ku_um_per_v={ku_um_per_v} must be a finite number > 0")
    if not (span_um > 0.0 and math.isfinite(span_um)):
        raise ConfigError(f"ranges_from_identified: span_um={span_um} must be a finite number > 0")
    lo, hi = ku_margin
    if not 0.0 < lo < 1.0 < hi:
        raise ConfigError(f"ranges_from_identified: ku_margin={ku_margin} must satisfy 0 < low < 1 < high")
    if not offset_per_span >= 0.0:
        raise ConfigError(f"ranges_from_identified: offset_per_span={offset_per_span} must be >= 0")
    return ranges_from_step(fit, ku=(lo * ku_um_per_v, hi * ku_um_per_v), offset=offset_per_span * span_um)


def arc_config_from_ranges(r: PhysicalRanges, base: ARCConfig | None = None) -> ARCConfig:
    """The chapter-3 ARC with bounds derived from ``r``; θ̂(0) is the base's, moved inside."""
    base = base or ARCConfig.thesis_ch3()
    lo, hi = arc_bounds(r)
    th0 = tuple(min(max(t, a), b) for t, a, b in zip(base.theta0[:4], lo, hi))
    return base.with_(theta0=th0 + base.theta0[4:], theta_min=lo + base.theta_min[4:],
                      theta_max=hi + base.theta_max[4:])


# --------------------------------------------------------------------- step (§3.2.2)
@dataclass(frozen=True)
class StepFit:
    """y(t) = y_pre + K [1 - a e^{-(t-td)/τ1} - (1-a) e^{-(t-td)/τ2}] for t > td."""

    gain_um: float
    fast_fraction: float
    tau1_s: float
    tau2_s: float
    delay_s: float
    rms_residual_um: float
    step_v: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def _two_pole_step(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    K, a, t1, t2, td = p
    s = np.maximum(t - td, 0.0)
    return K * (1.0 - a * np.exp(-s / t1) - (1.0 - a) * np.exp(-s / t2))


def fit_step(t_s: np.ndarray, y_um: np.ndarray, step_v: float, rate_hz: float,
             notches: tuple[Notch, ...] = (Notch(5100.0, 1500.0), Notch(5800.0, 1500.0))) -> StepFit:
    """Fit the two first-order terms to a step recorded from t = 0 (step instant)."""
    from scipy.optimize import least_squares
    from scipy.signal import filtfilt

    t = np.asarray(t_s, dtype=float)
    y = np.asarray(y_um, dtype=float)
    if t.size < 20 or t.shape != y.shape:
        raise DataError(f"step fit: need matching t and y with at least 20 samples, got {t.shape}, {y.shape}")
    pre = y[t < 0.0]
    if pre.size < 3:
        raise DataError("step fit: the record needs samples before the step (t < 0)")
    y_pre = float(np.mean(pre))
    yf = y - y_pre
    for n in notches:
        if n.freq_hz < 0.5 * rate_hz:
            b0, b1, b2, a1, a2 = n.coefficients(1.0 / rate_hz)
            yf = filtfilt([b0, b1, b2], [1.0, a1, a2], yf)
    m = t >= 0.0
    tt, yy = t[m], yf[m]
    K0 = float(np.mean(yy[-max(3, yy.size // 20):]))
    if abs(K0) < 1e-6:
        raise DataError("step fit: the output did not move")
    p0 = np.array([K0, 0.8, 1.5e-4, 2.4e-3, 1e-4])
    lb = [K0 * 0.3 if K0 > 0 else K0 * 3, 0.05, 1e-5, 3e-4, 0.0]
    ub = [K0 * 3 if K0 > 0 else K0 * 0.3, 0.999, 1e-3, 5e-2, 1e-3]
    sol = least_squares(lambda p: _two_pole_step(p, tt) - yy, p0, bounds=(lb, ub), x_scale="jac")
    K, a, t1, t2, td = sol.x
    if t1 > t2:                                   # keep τ1 the fast one
        K, a, t1, t2 = K, 1.0 - a, t2, t1
    rms = float(np.sqrt(np.mean(sol.fun ** 2)))
    return StepFit(float(K), float(a), float(t1), float(t2), float(td), rms, step_v)


def step_response(bridge: Bridge, step_v: float = 2.0, start_v: float = 0.0, rate_hz: int = 50_000,
                  window_s: float = 5e-3, pre_s: float = 1e-3, u_min_v: float = -2.0,
                  u_max_v: float = 10.0) -> tuple[StepFit, np.ndarray, np.ndarray]:
    """Apply ``start_v`` → ``start_v + step_v`` and fit the first ``window_s`` (the bridge should
    already hold ``start_v`` after a full-loop initialisation). Returns (fit, t, y)."""
    bridge.configure(BridgeConfig(sample_rate_hz=rate_hz, u_min_v=u_min_v, u_max_v=u_max_v, safe_v=start_v))
    n_pre = int(round(pre_s * rate_hz))
    n = int(round(window_s * rate_hz))
    u = np.concatenate([np.full(n_pre, start_v), np.full(n, start_v + step_v)])
    bridge.arm()
    try:
        res = bridge.stream(u)
    finally:
        bridge.disarm()
    # sample k is measured with output k applied: the step acts from sample n_pre on
    t = (np.arange(u.size) - n_pre) / rate_hz
    return fit_step(t, res.y_um, step_v, rate_hz), t, res.y_um


# --------------------------------------------------------------------- frequency response (fig. 3.4)
DEFAULT_FREQS_HZ: tuple[float, ...] = (20, 50, 100, 200, 300, 500, 1000, 2000, 3000, 4000, 4500, 4800, 5000,
                                       5100, 5200, 5400, 5600, 5800, 6000, 6500, 7000, 8000, 10000, 12000)


@dataclass
class FrequencyResponse:
    freqs_hz: np.ndarray
    offsets_v: tuple[float, ...]
    gain_um_per_v: np.ndarray      # (n_offsets, n_freqs)
    phase_deg: np.ndarray          # (n_offsets, n_freqs)
    amp_v: float

    def flat_below(self, f_hz: float) -> tuple[float, float]:
        """Largest relative gain deviation from the lowest frequency, and largest |phase| (deg),
        over all offsets, for frequencies <= f_hz."""
        m = self.freqs_hz <= f_hz
        g = self.gain_um_per_v[:, m]
        dev = float(np.max(np.abs(g / g[:, :1] - 1.0)))
        return dev, float(np.max(np.abs(self.phase_deg[:, m])))

    def peak_hz(self) -> np.ndarray:
        return self.freqs_hz[np.argmax(self.gain_um_per_v, axis=1)]


def _lockin(t: np.ndarray, x: np.ndarray, f: float) -> complex:
    w = 2 * math.pi * f
    A = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t), t - t.mean()])
    c, *_ = np.linalg.lstsq(A, x, rcond=None)
    return complex(c[0], c[1])     # x ≈ Re{C e^{jwt}}·… : sin coef + j cos coef


def frequency_response(bridge: Bridge, offsets_v: tuple[float, ...] = (-1.0, 0.0, 2.0, 3.0),
                       freqs_hz: tuple[float, ...] = DEFAULT_FREQS_HZ, amp_v: float = 0.035,
                       rate_hz: int = 50_000, settle_s: float = 0.01, measure_s: float = 0.02,
                       move_rate_v_per_s: float = 10.0, start_v: float = 0.0,
                       u_min_v: float = -2.0, u_max_v: float = 10.0) -> FrequencyResponse:
    """Stepped small sines (amp_v ≈ 40 nm of output, as in §3.2.2) around each offset."""
    fs = rate_hz
    freqs = np.array([f for f in freqs_hz if f < 0.45 * fs], dtype=float)
    if freqs.size == 0:
        raise ConfigError(f"frequency_response: no frequency below 0.45·rate ({0.45 * fs} Hz)")
    bridge.configure(BridgeConfig(sample_rate_hz=fs, u_min_v=u_min_v, u_max_v=u_max_v, safe_v=start_v))
    gain = np.zeros((len(offsets_v), freqs.size))
    phase = np.zeros_like(gain)
    bridge.arm()
    try:
        cur = start_v
        for i, off in enumerate(offsets_v):
            n_move = max(1, int(abs(off - cur) / move_rate_v_per_s * fs))
            bridge.stream(np.concatenate([np.linspace(cur, off, n_move), np.full(int(0.1 * fs), off)]))
            cur = off
            for j, f in enumerate(freqs):
                cycles_settle = max(2, math.ceil(settle_s * f))
                cycles_meas = max(4, math.ceil(measure_s * f))
                n_s = int(round(cycles_settle * fs / f))
                n_m = int(round(cycles_meas * fs / f))
                k = np.arange(n_s + n_m)
                t = k / fs
                u = off + amp_v * np.sin(2 * math.pi * f * t)
                res = bridge.stream(u)
                tm, ym, um = t[n_s:], res.y_um[n_s:], u[n_s:]
                cy = _lockin(tm, ym, f)
                cu = _lockin(tm, um, f)
                h = cy / cu
                gain[i, j] = abs(h)
                phase[i, j] = math.degrees(math.atan2(h.imag, h.real))
        back = max(1, int(abs(cur - start_v) / move_rate_v_per_s * fs))
        bridge.stream(np.linspace(cur, start_v, back))
    finally:
        bridge.disarm()
    phase = np.degrees(np.unwrap(np.radians(phase), axis=1))
    return FrequencyResponse(freqs, tuple(offsets_v), gain, phase, amp_v)


# --------------------------------------------------------------------- loop slope k_u (§3.3.1)
@dataclass(frozen=True)
class LoopSlope:
    """k_u as §3.3.1 defines it: the slope of the loop that covers the desired operation."""

    ku_um_per_v: float          # chord: output span / input span of the settled loop
    u_span_v: float
    y_span_um: float
    start_v: float


def loop_slope(bridge: Bridge, span_um: float, start_v: float = 0.0, freq_hz: float = 1.0,
               cycles: int = 3, rate_hz: int = 1000, u_min_v: float = -2.0,
               u_max_v: float = 10.0) -> LoopSlope:
    """Cycle u = start + A/2 (1 - cos 2πft) slowly (quasi-static, default 1 Hz) from ``start_v``
    and return the chord slope of the last cycle; A is refined twice so that the loop spans
    ``span_um``. The bridge should hold ``start_v`` after a full-loop initialisation; it is
    left there (the cycles end at the start input)."""
    if not span_um > 0.0:
        raise ConfigError(f"loop_slope: span_um={span_um} must be > 0")
    fs = rate_hz
    bridge.configure(BridgeConfig(sample_rate_hz=fs, u_min_v=u_min_v, u_max_v=u_max_v, safe_v=start_v))
    n = int(round(cycles * fs / freq_hz))
    t = np.arange(n + 1) / fs
    shape = 0.5 * (1.0 - np.cos(2 * math.pi * freq_hz * t))
    last = int(round(fs / freq_hz))
    a_v = span_um / 1.2                                    # first guess: the thesis's upper k_u
    bridge.arm()
    try:
        for _ in range(3):
            if start_v + a_v > u_max_v:
                raise ConfigError(f"loop_slope: a {span_um} um loop from {start_v} V needs more than "
                                  f"{u_max_v} V")
            u = start_v + a_v * shape
            y = bridge.stream(u).y_um
            y_span = float(np.ptp(y[-last:]))
            if y_span <= 0.0:
                raise DataError("loop_slope: the output did not move")
            ku = y_span / a_v
            a_v = span_um / ku
    finally:
        bridge.disarm()
    return LoopSlope(ku, float(np.ptp(u[-last:])), y_span, start_v)


def theta0_from(fit: StepFit, ku_um_per_v: float, theta4: float = 0.0) -> tuple[float, float, float, float]:
    """θ̂(0) of eq. 3.5 from an identified step (b0 = fast fraction, τ = τ2) and k_u."""
    b0, tau = fit.fast_fraction, fit.tau2_s
    return (1.0 / (b0 * ku_um_per_v), 1.0 / (tau * b0 * ku_um_per_v), 1.0 / (tau * b0), theta4)


def with_identified_theta0(cfg: ARCConfig, fit: StepFit, ku_um_per_v: float) -> ARCConfig:
    """``cfg`` with θ̂1..θ̂3(0) from the identified step and k_u (:func:`theta0_from`), clamped to
    its bounds; θ̂4(0) and the harmonic amplitudes' θ̂(0) are kept."""
    th = theta0_from(fit, ku_um_per_v)
    th0 = tuple(min(max(t, lo), hi) for t, lo, hi in zip(th[:3], cfg.theta_min, cfg.theta_max))
    return cfg.with_(theta0=th0 + tuple(cfg.theta0[3:]))


@dataclass(frozen=True)
class Identification:
    """What the dynamics identification found, for the controllers that use it: the §3.2.2 step
    fit (θ̂(0), the dynamics inverse of §3.5's feedforward) and k_u of the loop (§3.3.1)."""

    step: StepFit | None = None
    ku_um_per_v: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"step": None if self.step is None else self.step.as_dict(), "ku_um_per_v": self.ku_um_per_v}

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, where: str = "identification") -> Identification:
        """From :meth:`as_dict` (e.g. the ``identification`` object of a saved controller config)."""
        d = d or {}
        step = d.get("step")
        fit = None
        if step is not None:
            if not isinstance(step, dict):
                raise ConfigError(f"{where}: 'step' must be an object of the step fit's fields")
            names = set(StepFit.__dataclass_fields__)
            if set(step) != names:
                raise ConfigError(f"{where}: 'step' needs exactly the keys {sorted(names)}, got {sorted(step)}")
            try:
                fit = StepFit(**{k: float(v) for k, v in step.items()})
            except (TypeError, ValueError):
                raise ConfigError(f"{where}: 'step' values must be numbers") from None
        ku = d.get("ku_um_per_v")
        if ku is not None:
            if not isinstance(ku, (int, float)) or not ku > 0.0:
                raise ConfigError(f"{where}: 'ku_um_per_v' must be a number > 0, got {ku!r}")
            ku = float(ku)
        return cls(fit, ku)


# --------------------------------------------------------------------- saved configuration
def save_controller_config(path: str | Path, cfg: ARCConfig, identification: dict[str, Any] | None = None) -> Path:
    """Write the ARC configuration (and what it was derived from) as versioned JSON."""
    p = Path(path)
    doc = {"format": CONFIG_FORMAT, "version": CONFIG_VERSION,
           "units": {"y": "um", "u": "V", "t": "s"},
           "arc": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
           "identification": identification or {}}
    p.write_text(json.dumps(doc, indent=2, default=numpy_json_default) + "\n", encoding="utf-8")
    return p


def load_controller_config(path: str | Path) -> tuple[ARCConfig, dict[str, Any]]:
    """Read a file written by :func:`save_controller_config`; errors name the file and key."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"controller config {p} does not exist") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"controller config {p} is not valid JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != CONFIG_FORMAT:
        raise ConfigError(f"controller config {p}: 'format' must be {CONFIG_FORMAT!r}")
    if doc.get("version") != CONFIG_VERSION:
        raise ConfigError(f"controller config {p}: version {doc.get('version')!r} not supported "
                          f"(this build reads {CONFIG_VERSION})")
    arc = doc.get("arc")
    if not isinstance(arc, dict):
        raise ConfigError(f"controller config {p}: missing 'arc' object")
    allowed = set(ARCConfig.__dataclass_fields__)
    bad = sorted(set(arc) - allowed)
    if bad:
        raise ConfigError(f"controller config {p}: unknown key(s) in 'arc': {bad}; allowed: {sorted(allowed)}")
    missing = sorted(allowed - set(arc) - {"u_min_v", "u_max_v", "theta4_at_rest"})
    if missing:
        raise ConfigError(f"controller config {p}: 'arc' lacks key(s) {missing}")
    try:
        kw = {k: (v if isinstance(v, bool) else tuple(float(x) for x in v) if isinstance(v, list) else float(v))
              for k, v in arc.items()}
    except (TypeError, ValueError):
        raise ConfigError(f"controller config {p}: 'arc' values must be numbers or lists of numbers") from None
    return ARCConfig(**kw), doc.get("identification", {})  # type: ignore[arg-type]
