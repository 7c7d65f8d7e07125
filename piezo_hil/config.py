"""One TOML configuration for the whole bench, validated once on load.

The defaults reproduce the thesis bench (Zhong 2014): a P-753-class stage behind an
E-501-class amplifier (gain 10, control input -2..10 V, 12 µm travel), the ARC loop at
50 kHz (§3.4.1) or 10 kHz with harmonics (§4.5.1), the initialisation and major loop of
§2.2.3, and the controller settings of §3.4.1 / §4.5.1.

Usage::

    cfg = load_config("bench.toml", {"controller.k": 8000})
    print(config_to_toml(cfg))        # the effective configuration

Every error is a :class:`~piezo_hil.errors.ConfigError` whose message names the full
dotted key (``controller.k``), where the value came from, and the allowed values.

Controller settings that depend on the controller type (k, ε, Γ, θ̂(0), θmin, θmax,
d_max, harmonics, the servo rate) may be left out: they are then filled in from the
thesis values of that type when the file is loaded, so the printed effective
configuration always shows concrete numbers.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from piezo_hil.errors import ConfigError

CONTROLLER_TYPES = ("arc", "arc_dahl", "arc_harmonic_time", "arc_harmonic_disp", "pid", "smc")
TRAJECTORY_KINDS = ("sine", "profile", "pseudo_triangle", "square", "file")
PROFILES = ("a", "b", "c", "d", "e", "f")
RERUN_MODES = ("off", "spawn", "connect", "save")
SINK_HOSTS = ("process", "thread")
IDENTIFY_METHODS = ("robust", "derivative")
INF = math.inf


def _f(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
       lo_open: bool = False, choices: tuple[Any, ...] | None = None, optional: bool = False,
       live: bool = False) -> Any:
    """A config field with its documentation and allowed values (used by the validator)."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices,
            "optional": optional, "live": live}
    if isinstance(default, list):
        return field(default_factory=lambda d=default: list(d), metadata=meta)
    return field(default=default, metadata=meta)


# --- sections -----------------------------------------------------------------------------
@dataclass
class StageConfig:
    """The stage and its amplifier (§2.2.2). Voltages are the control input u, before the gain."""

    u_min_v: float = _f(-2.0, "lowest control input (V, before the amplifier gain)", lo=-2.0, hi=12.0)
    u_max_v: float = _f(10.0, "highest control input (V, before the amplifier gain)", lo=-2.0, hi=12.0)
    safe_v: float = _f(0.0, "output the bridge holds when disarmed or faulted (V)", lo=-2.0, hi=12.0)
    amplifier_gain: float = _f(10.0, "amplifier voltage gain (V/V)", lo=0.0, lo_open=True, hi=1000.0)
    travel_um: float = _f(12.0, "measurable travel of the sensor (µm)", lo=0.0, lo_open=True, hi=1000.0)


@dataclass
class BridgeSection:
    """How to reach the DAC/ADC bridge and the limits its firmware enforces."""

    url: str = _f("twin://", "bridge URL: twin://, serial:///dev/ttyACM0, socket://HOST:PORT, usb://VID:PID")
    timeout_s: float = _f(2.0, "how long to wait for an answer from the bridge (s)", lo=0.0, lo_open=True, hi=600.0)
    slew_v_per_s: float = _f(50_000.0, "output slew-rate limit enforced by the firmware (V/s)",
                             lo=0.0, lo_open=True, hi=1e7)
    watchdog_s: float = _f(1.0, "firmware watchdog: the bridge goes safe after this long without the host (s)",
                           lo=0.001, hi=60.0)


@dataclass
class RatesConfig:
    """Sample rates. 0 for servo_hz means: 50 kHz for chapter-3 controllers (§3.4.1),
    10 kHz for the harmonic controllers of chapter 4 (§4.5.1)."""

    servo_hz: float = _f(0.0, "closed-loop rate (Hz); 0: by controller type (50 kHz, 10 kHz harmonic)",
                         lo=0.0, hi=200_000.0)
    stream_hz: float = _f(0.0, "open-loop (initialisation, identification) sample rate (Hz); 0: the servo rate, "
                               "so the initialised state carries into tracking (the twin restarts on a rate "
                               "change), and 1 kHz for validate and feedforward",
                          lo=0.0, hi=200_000.0)


@dataclass
class InitConfig:
    """Full-loop initialisation (§2.2.3, §3.2.1): 0 → top → bottom at a slow rate, then hold."""

    rate_v_per_s: float = _f(0.1, "ramp rate (V/s)", lo=0.0, lo_open=True, hi=100.0)
    top_v: float = _f(10.0, "top of the ramp (V)", lo=-2.0, hi=12.0)
    bottom_v: float = _f(-2.0, "bottom of the ramp, held at the end (V)", lo=-2.0, hi=12.0)
    hold_s: float = _f(10.0, "hold at the bottom (s)", lo=0.0, hi=3600.0)


@dataclass
class IdentifyConfig:
    """Hysteresis identification from the major loop (§2.2.3, §2.4)."""

    loop_bottom_v: float = _f(-2.0, "bottom of the major loop (V)", lo=-2.0, hi=12.0)
    loop_top_v: float = _f(7.0, "top of the major loop (V)", lo=-2.0, hi=12.0)
    rate_v_per_s: float = _f(0.1, "ramp rate of the major loop (V/s)", lo=0.0, lo_open=True, hi=100.0)
    poly_order: int = _f(4, "order of the shaping polynomial h1..hN (eq. 2.8)", lo=1, hi=8)
    method: str = _f("robust", "fit method: robust (variable projection, no derivative of data) or derivative "
                               "(eq. 2.13-2.14)", choices=IDENTIFY_METHODS)
    model_file: str = _f(".piezo-hil/model.dahl.json", "where identify saves the model and later runs load it")
    dynamics: bool = _f(False, "identify also the dynamics: §3.2.2's 2 V step from the initialised state at 0 V and "
                               "k_u of a slow loop of the trajectory's span from trajectory.start_v, each after its "
                               "own full-loop initialisation; saved to identify.controller_file")
    controller_file: str = _f(".piezo-hil/controller.json",
                              "the controller configuration saved from the dynamics identification (§3.2.2 step "
                              "fit, k_u of the loop); tracking loads it when it exists (identified θ̂(0), "
                              "arc_dahl's model driven at g_d = H⁻¹ y_d)")


@dataclass
class FeedforwardSection:
    """Open-loop tracking with the inverse model (§2.6): triangles at several speeds."""

    span_um: float = _f(10.0, "span of the triangle (µm)", lo=0.0, lo_open=True, hi=1000.0)
    speeds_um_s: list[float] = _f([0.2, 2.0, 40.0], "triangle speeds (µm/s); the thesis's 0.2, 2 and 40",
                                  lo=0.0, lo_open=True, hi=1e6)
    ramps: int = _f(4, "legs of the triangle (up, down, ...)", lo=2, hi=1000)


@dataclass
class PidConfig:
    """PID with a notch at the stage resonance. Starting values, not from the thesis: tune on the bench."""

    kp: float = _f(0.5, "proportional gain (V/µm)", lo=0.0, hi=1e6)
    ki: float = _f(10_000.0, "integral gain (V/(µm·s)); 10000 is about the most aggressive stable PI on the twin",
                   lo=0.0, hi=1e9)
    kd: float = _f(0.0, "derivative gain (V·s/µm)", lo=0.0, hi=1e3)
    notch_hz: float = _f(5600.0, "notch centre (Hz); 0 disables it (§3.5.2: resonance near 5.6 kHz)",
                         lo=0.0, hi=100_000.0)
    notch_zeta: float = _f(0.3, "notch damping ratio", lo=0.0, lo_open=True, hi=10.0)


@dataclass
class SmcConfig:
    """Hysteresis-inverse feedforward + integral sliding mode (after Bashash & Jalili 2007).
    Starting values, not from the thesis."""

    g_um_per_v: float = _f(1.1, "nominal static gain left once the inverse removed the hysteresis (µm/V)",
                           lo=0.0, lo_open=True, hi=1000.0)
    lam: float = _f(2 * math.pi * 150.0, "sliding surface slope λ (1/s)", lo=0.0, lo_open=True, hi=1e7)
    kappa: float = _f(2 * math.pi * 300.0, "reaching-law gain κ (1/s)", lo=0.0, hi=1e7)
    eta: float = _f(50.0, "switching gain η (µm/s)", lo=0.0, hi=1e7)
    boundary_um: float = _f(0.01, "boundary-layer width φ (µm)", lo=0.0, lo_open=True, hi=100.0)
    inverse: str = _f("dahl", "feedforward inverse: dahl (the identified model, if any) or linear (y/g)",
                      choices=("dahl", "linear"))


@dataclass
class LiveBounds:
    """Ranges within which a running controller's gains and trajectory may be changed live."""

    k: list[float] = _f([1000.0, 20000.0], "allowed range of controller.k [lo, hi]")
    epsilon: list[float] = _f([1e8, 1e12], "allowed range of controller.epsilon [lo, hi]")
    d_max: list[float] = _f([0.0, 5000.0], "allowed range of controller.d_max [lo, hi]")
    gamma_scale: list[float] = _f([0.1, 10.0], "allowed ratio of a live Γ entry to the configured one [lo, hi]")
    max_frequency_hz: float = _f(200.0, "highest trajectory frequency accepted live (Hz)", lo=0.0, lo_open=True,
                                 hi=5000.0)


@dataclass
class ControllerConfig:
    """The tracking controller (ch. 3–4). Omitted gains are filled from the thesis for the type."""

    type: str = _f("arc", "controller", choices=CONTROLLER_TYPES)
    k: float | None = _f(None, "feedback gain k (eq. 3.23); thesis 7000 (ch. 3), 8000 (ch. 4)",
                         lo=0.0, lo_open=True, hi=1e9, optional=True, live=True)
    epsilon: float | None = _f(None, "robust-feedback ε; thesis 8e10 (ch. 3), 1e10 (ch. 4)",
                               lo=0.0, lo_open=True, hi=1e16, optional=True, live=True)
    gamma: list[float] | None = _f(None, "adaptation rates, diagonal of Γ (one per θ entry)",
                                   lo=0.0, hi=1e12, optional=True, live=True)
    theta0: list[float] | None = _f(None, "initial estimate θ̂(0)", optional=True)
    theta_min: list[float] | None = _f(None, "lower bounds of θ (projection)", optional=True)
    theta_max: list[float] | None = _f(None, "upper bounds of θ (projection)", optional=True)
    d_max: float | None = _f(None, "bound on the lumped uncertainty |Δ|; thesis 1200 (ch. 3), 500 (ch. 4)",
                             lo=0.0, hi=1e9, optional=True, live=True)
    harmonics: list[int] | None = _f(None, "harmonic orders n; thesis [1, 3, 5] in time (§4.5.1), [1] in "
                                           "displacement (§4.6.2)", lo=1, hi=50, optional=True)
    harmonic_phase: str = _f("identified", "phase the time harmonics adapt on: identified (each pair on its basis "
                                           "turned by the phase of the path from v to e at its frequency, from the "
                                           "identified dynamics, when identify.controller_file holds them) or thesis "
                                           "(eq. 3.15 as printed)", choices=("identified", "thesis"))
    displacement_period_um: float = _f(0.0, "period of the displacement harmonics (µm); 0: twice the span",
                                       lo=0.0, hi=1e4)
    filter_zeta: float = _f(1.0, "trajectory filter damping ζ (eq. 3.24)", lo=0.0, lo_open=True, hi=10.0)
    filter_wn_rad_s: float = _f(2 * math.pi * 100.0, "trajectory filter natural frequency ωn (rad/s, eq. 3.24)",
                                lo=0.0, lo_open=True, hi=1e7)
    pid: PidConfig = field(default_factory=PidConfig)
    smc: SmcConfig = field(default_factory=SmcConfig)
    live_bounds: LiveBounds = field(default_factory=LiveBounds)


@dataclass
class TrajectoryConfig:
    """The reference to track. amplitude_um is half the peak-to-peak span: a sine is
    offset + amplitude·(1 - cos 2πft), so the thesis's 1200(1 - cos 2πft) nm is amplitude 1.2."""

    kind: str = _f("sine", "trajectory kind", choices=TRAJECTORY_KINDS)
    amplitude_um: float = _f(1.2, "half the peak-to-peak span (µm)", lo=0.0, hi=1000.0, live=True)
    frequency_hz: float = _f(100.0, "fundamental frequency (Hz)", lo=0.0, lo_open=True, hi=5000.0, live=True)
    offset_um: float = _f(0.0, "lowest point of the trajectory (µm), above the position it starts from "
                               "(see start_v)", lo=0.0, hi=1000.0, live=True)
    periods: int = _f(20, "number of periods to track", lo=1, hi=1_000_000)
    profile: str = _f("a", "profile of Table 3.2 (kind = \"profile\")", choices=PROFILES)
    constant_velocity_fraction: float = _f(0.8, "share of a period at constant velocity (pseudo_triangle, §4.5.2)",
                                           lo=0.0, lo_open=True, hi=1.0)
    file: str = _f("", "CSV of t_s, y_um (kind = \"file\")")
    start_v: float = _f(0.0, "input held before tracking starts (V); the trajectory is anchored at the position "
                             "it gives, plus offset_um (§3.4.1: a loop starting from zero input)", lo=-2.0, hi=12.0)


@dataclass
class RecordingConfig:
    """Where runs are recorded."""

    mcap: bool = _f(True, "write an MCAP file per run")
    mcap_dir: str = _f("runs", "directory of the MCAP files")
    rerun: str = _f("off", "live Rerun view", choices=RERUN_MODES)
    rerun_target: str = _f("", "gRPC URL for rerun = \"connect\" (empty: the viewer's default), "
                               "file path for rerun = \"save\"")
    sinks_in: str = _f("process", "where the sinks run: \"process\" (a sink-host process fed through shared "
                                  "memory; the loop's cost is the copy) or \"thread\" (threads of this "
                                  "process, sharing its interpreter lock with the loop)", choices=SINK_HOSTS)


@dataclass
class ServiceConfig:
    """The long-running service (`piezo-hil serve`). It binds to 127.0.0.1 only."""

    port: int = _f(8765, "TCP port on 127.0.0.1 (0: any free port)", lo=0, hi=65535)
    state_dir: str = _f(".piezo-hil", "directory of the state file, the token file and service.json")
    lease_s: float = _f(10.0, "a client's lease expires this long after its last renewal (s)",
                        lo=0.0, lo_open=True, hi=3600.0)
    stop_timeout_s: float = _f(10.0, "how long to wait for a stopped job to finish before disarming anyway (s)",
                               lo=0.0, lo_open=True, hi=600.0)


@dataclass
class Config:
    """The whole configuration. Build it with :func:`load_config`."""

    stage: StageConfig = field(default_factory=StageConfig)
    bridge: BridgeSection = field(default_factory=BridgeSection)
    rates: RatesConfig = field(default_factory=RatesConfig)
    init: InitConfig = field(default_factory=InitConfig)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    feedforward: FeedforwardSection = field(default_factory=FeedforwardSection)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)


# --- thesis defaults by controller type -------------------------------------------------------
_CH3 = {  # §3.4.1
    "k": 7000.0, "epsilon": 8e10, "d_max": 1200.0,
    "theta0": [1.6, 600.0, 600.0, 0.0], "theta_min": [0.9, 180.0, 220.0, -600.0],
    "theta_max": [2.4, 2400.0, 1670.0, 600.0], "gamma": [8.0, 8e5, 8e5, 1e6], "harmonics": [],
}


def _ch4(harmonics: list[int]) -> dict[str, Any]:
    """§4.5.1: θ = [θ1, θ2, θ3, A0/2, (a_n, b_n) per harmonic]; ±500 except ±50 for n ≥ 5."""
    amp = [50.0 if n >= 5 else 500.0 for n in harmonics for _ in range(2)]
    return {
        "k": 8000.0, "epsilon": 1e10, "d_max": 500.0,
        "theta0": [1.6, 600.0, 600.0, 0.0] + [0.0] * (2 * len(harmonics)),
        "theta_min": [0.9, 180.0, 220.0, -500.0] + [-a for a in amp],
        "theta_max": [2.4, 2400.0, 1670.0, 500.0] + amp,
        "gamma": [8.0, 8e5, 8e5, 2e6] + [2e6] * (2 * len(harmonics)), "harmonics": list(harmonics),
    }


def theta_length(ctrl: ControllerConfig) -> int:
    """Number of θ entries the controller type adapts (0 for pid and smc)."""
    if ctrl.type in ("arc", "arc_dahl"):
        return 4
    if ctrl.type in ("arc_harmonic_time", "arc_harmonic_disp"):
        return 4 + 2 * len(ctrl.harmonics or [])
    return 0


def thesis_defaults(ctype: str, harmonics: list[int] | None = None) -> dict[str, Any]:
    """The thesis's controller settings for a type (empty for pid and smc, which have their own tables)."""
    if ctype in ("arc", "arc_dahl"):
        return copy.deepcopy(_CH3)
    if ctype == "arc_harmonic_time":
        return _ch4(harmonics if harmonics is not None else [1, 3, 5])
    if ctype == "arc_harmonic_disp":
        return _ch4(harmonics if harmonics is not None else [1])
    return {}


def servo_rate_hz(cfg: Config) -> float:
    """The closed-loop rate: rates.servo_hz, or 50 kHz (ch. 3) / 10 kHz (ch. 4) by controller type."""
    if cfg.rates.servo_hz > 0:
        return cfg.rates.servo_hz
    return 10_000.0 if cfg.controller.type.startswith("arc_harmonic") else 50_000.0


# --- loading ---------------------------------------------------------------------------------
def _where(source: str) -> str:
    return f" (from {source})" if source else ""


def _type_name(v: Any) -> str:
    return {bool: "boolean", int: "integer", float: "number", str: "string", list: "list",
            dict: "table"}.get(type(v), type(v).__name__)


def _fmt(v: Any) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v)


def _range_text(lo: float | None, hi: float | None, lo_open: bool) -> str:
    if lo is None and hi is None:
        return ""
    left = "(" if lo_open else "["
    return f"{left}{_num(lo if lo is not None else -INF)}, {_num(hi if hi is not None else INF)}]"


def _num(x: float) -> str:
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e6:
        return str(int(x))
    return f"{x:g}"


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _scalar_kind(tp: Any) -> tuple[Any, bool]:
    """(element type, is_list) of an annotation such as float, list[float], float | None."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) in (typing.Union, getattr(__import__("types"), "UnionType")):
        tp = args[0]
    if typing.get_origin(tp) is list:
        return typing.get_args(tp)[0], True
    return tp, False


def _check_scalar(key: str, v: Any, tp: Any, meta: Mapping[str, Any], source: str) -> Any:
    lo, hi, lo_open, choices = meta["lo"], meta["hi"], meta["lo_open"], meta["choices"]
    if tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"config key '{key}'{_where(source)}: must be true or false, "
                              f"got {_fmt(v)} ({_type_name(v)})")
        return v
    if tp in (int, float):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (tp is int and not isinstance(v, int)):
            want = "an integer" if tp is int else "a number"
            raise ConfigError(f"config key '{key}'{_where(source)}: must be {want}"
                              f"{' in ' + _range_text(lo, hi, lo_open) if lo is not None or hi is not None else ''}, "
                              f"got {_fmt(v)} ({_type_name(v)})")
        if tp is float:
            v = float(v)
            if not math.isfinite(v):
                raise ConfigError(f"config key '{key}'{_where(source)}: must be a finite number, got {v}")
        below = lo is not None and (v <= lo if lo_open else v < lo)
        above = hi is not None and v > hi
        if below or above:
            raise ConfigError(f"config key '{key}'{_where(source)}: {_num(v)} is out of range; "
                              f"allowed {_range_text(lo, hi, lo_open)}")
        return v
    if tp is str:
        if not isinstance(v, str):
            raise ConfigError(f"config key '{key}'{_where(source)}: must be a string, "
                              f"got {_fmt(v)} ({_type_name(v)})")
        if choices is not None and v not in choices:
            raise ConfigError(f"config key '{key}'{_where(source)}: {_fmt(v)} is not allowed; "
                              f"allowed: {', '.join(choices)}")
        return v
    raise AssertionError(f"unsupported config type {tp!r} for {key}")  # a bug in this module


def _build(cls: type, data: Mapping[str, Any], prefix: str, sources: Mapping[str, str]) -> Any:
    """Build dataclass `cls` from a (possibly partial) TOML table, checking every key."""
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in data:
        if k not in fields:
            key = f"{prefix}{k}"
            section = f"[{prefix[:-1]}]" if prefix else "the top level"
            src = sources.get(key) or next((v for s, v in sources.items() if s.startswith(key + ".")), "")
            raise ConfigError(f"unknown config key '{key}'{_where(src)}; "
                              f"allowed in {section}: {', '.join(fields)}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = f"{prefix}{name}"
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            sub = data.get(name, {})
            if not isinstance(sub, Mapping):
                raise ConfigError(f"config key '{key}'{_where(sources.get(key, ''))}: must be a table "
                                  f"([{key}]), got {_fmt(sub)} ({_type_name(sub)})")
            kwargs[name] = _build(tp, sub, key + ".", sources)
            continue
        if name not in data:
            continue
        v, meta, src = data[name], f.metadata, sources.get(key, "")
        elem, is_list = _scalar_kind(tp)
        if is_list:
            if not isinstance(v, list):
                raise ConfigError(f"config key '{key}'{_where(src)}: must be a list of "
                                  f"{'integers' if elem is int else 'numbers'}, got {_fmt(v)} ({_type_name(v)})")
            v = [_check_scalar(f"{key}[{i}]", x, elem, meta, src) for i, x in enumerate(v)]
        else:
            v = _check_scalar(key, v, elem, meta, src)
        kwargs[name] = v
    return cls(**kwargs)


def _set_dotted(tree: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"bad config key '{key}': use dotted names such as controller.k")
    node = tree
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"config key '{key}': '{p}' is a value, not a table")
        node = nxt
    node[parts[-1]] = value


def parse_value(text: str) -> Any:
    """A command-line value as TOML (8000, 1e10, true, [1, 3, 5], "x"); bare words are strings."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_assignment(text: str) -> tuple[str, Any]:
    """'controller.k=8000' -> ('controller.k', 8000)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"bad override '{text}': expected KEY=VALUE, for example controller.k=8000")
    return key.strip(), parse_value(value.strip())


def _leaf_keys(tree: Mapping[str, Any], prefix: str = "") -> list[str]:
    out: list[str] = []
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out += _leaf_keys(v, f"{prefix}{k}.")
        out.append(f"{prefix}{k}")
    return out


def read_config_text(path: str | Path) -> str:
    """The text of a configuration file (ConfigError naming the file if it cannot be read)."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config file {p}: {exc.strerror or exc}") from None


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None, *,
                override_source: str = "override", text: str | None = None) -> Config:
    """Read `path` (TOML; None: the defaults) and apply dotted-key `overrides`, then validate.

    `text`, when given, is used as the file's content instead of reading `path` again (the
    service reads its file once at start). Raises ConfigError naming the key, its source
    and the allowed values.
    """
    tree: dict[str, Any] = {}
    sources: dict[str, str] = {}
    if path is not None or text is not None:
        p = Path(path) if path is not None else Path("<config>")
        if text is None:
            text = read_config_text(p)
        try:
            tree = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {p} is not valid TOML: {exc}") from None
        sources = {k: str(p) for k in _leaf_keys(tree)}
    for key, value in (overrides or {}).items():
        _set_dotted(tree, key, value)
        sources[key] = override_source
    cfg: Config = _build(Config, tree, "", sources)
    _resolve(cfg)
    _check(cfg, sources)
    return cfg


def _resolve(cfg: Config) -> None:
    """Fill the type-dependent controller settings the user left out with the thesis values."""
    c = cfg.controller
    d = thesis_defaults(c.type, c.harmonics)
    for name in ("k", "epsilon", "d_max", "gamma", "theta0", "theta_min", "theta_max", "harmonics"):
        if getattr(c, name) is None and name in d:
            setattr(c, name, d[name])
    if c.type in ("pid", "smc"):
        for name in ("gamma", "theta0", "theta_min", "theta_max", "harmonics"):
            if getattr(c, name) is None:
                setattr(c, name, [])
    if cfg.rates.servo_hz == 0:
        cfg.rates.servo_hz = servo_rate_hz(cfg)


def _err(key: str, sources: Mapping[str, str], msg: str) -> ConfigError:
    return ConfigError(f"config key '{key}'{_where(sources.get(key, ''))}: {msg}")


def _check(cfg: Config, src: Mapping[str, str]) -> None:
    """Checks that involve more than one key."""
    s = cfg.stage
    if not s.u_min_v < s.u_max_v:
        raise _err("stage.u_max_v", src, f"must be above stage.u_min_v ({_num(s.u_min_v)} V), got {_num(s.u_max_v)}")
    for key, v in (("stage.safe_v", s.safe_v), ("init.top_v", cfg.init.top_v), ("init.bottom_v", cfg.init.bottom_v),
                   ("trajectory.start_v", cfg.trajectory.start_v),
                   ("identify.loop_bottom_v", cfg.identify.loop_bottom_v),
                   ("identify.loop_top_v", cfg.identify.loop_top_v)):
        if not s.u_min_v <= v <= s.u_max_v:
            raise _err(key, src, f"{_num(v)} V is outside the stage limits; allowed "
                                 f"[{_num(s.u_min_v)}, {_num(s.u_max_v)}] (stage.u_min_v, stage.u_max_v)")
    if not cfg.init.bottom_v < cfg.init.top_v:
        raise _err("init.top_v", src, f"must be above init.bottom_v ({_num(cfg.init.bottom_v)} V)")
    if not cfg.identify.loop_bottom_v < cfg.identify.loop_top_v:
        raise _err("identify.loop_top_v", src, f"must be above identify.loop_bottom_v "
                                               f"({_num(cfg.identify.loop_bottom_v)} V)")
    _check_controller(cfg.controller, src)
    _check_trajectory(cfg, src)
    if cfg.recording.rerun == "save" and not cfg.recording.rerun_target:
        raise _err("recording.rerun_target", src, "needs a file path when recording.rerun = \"save\"")
    url = cfg.bridge.url
    if not ("://" in url or url.startswith("/") or re.fullmatch(r"COM\d+", url)):
        raise _err("bridge.url", src, f"{_fmt(url)} is not a bridge URL; allowed: twin://, serial://PATH, "
                                      "socket://HOST:PORT, usb://VID:PID, or a device path such as /dev/ttyACM0")


def _check_controller(c: ControllerConfig, src: Mapping[str, str]) -> None:
    n = theta_length(c)
    h = c.harmonics or []
    if c.type.startswith("arc_harmonic") and not h:
        raise _err("controller.harmonics", src, f"needs at least one harmonic order for type {_fmt(c.type)}")
    if len(set(h)) != len(h):
        raise _err("controller.harmonics", src, f"orders must be distinct, got {h}")
    for name in ("theta0", "theta_min", "theta_max", "gamma"):
        v = getattr(c, name) or []
        if len(v) != n:
            raise _err(f"controller.{name}", src, f"needs {n} entries for type {_fmt(c.type)}"
                       f"{f' with harmonics {h}' if h else ''}, got {len(v)}")
    lo, hi, th = c.theta_min or [], c.theta_max or [], c.theta0 or []
    for i in range(n):
        if not lo[i] <= hi[i]:
            raise _err(f"controller.theta_max[{i}]", src, f"{_num(hi[i])} is below controller.theta_min[{i}] "
                                                          f"({_num(lo[i])})")
        if not lo[i] <= th[i] <= hi[i]:
            raise _err(f"controller.theta0[{i}]", src, f"{_num(th[i])} is outside the bounds; allowed "
                                                       f"[{_num(lo[i])}, {_num(hi[i])}] (theta_min, theta_max)")
    b = c.live_bounds
    for name in ("k", "epsilon", "d_max", "gamma_scale"):
        pair = getattr(b, name)
        if len(pair) != 2 or not pair[0] <= pair[1] or pair[0] < 0:
            raise _err(f"controller.live_bounds.{name}", src, f"must be [lo, hi] with 0 <= lo <= hi, got {pair}")


def trajectory_peak_um(t: TrajectoryConfig) -> float | None:
    """Highest point of a parametric trajectory (None when the kind fixes its own shape)."""
    if t.kind in ("sine", "pseudo_triangle", "square"):
        return t.offset_um + 2.0 * t.amplitude_um
    return None


def _check_trajectory(cfg: Config, src: Mapping[str, str]) -> None:
    t = cfg.trajectory
    peak = trajectory_peak_um(t)
    if peak is not None and peak > cfg.stage.travel_um:
        room = max(0.0, (cfg.stage.travel_um - t.offset_um) / 2.0)
        raise _err("trajectory.amplitude_um", src,
                   f"the trajectory reaches {_num(peak)} µm (offset_um + 2·amplitude_um), beyond the "
                   f"{_num(cfg.stage.travel_um)} µm travel; allowed amplitude [0, {_num(room)}] µm "
                   f"at offset {_num(t.offset_um)} µm")
    if t.kind == "file" and not t.file:
        raise _err("trajectory.file", src, "needs a CSV path when trajectory.kind = \"file\"")


# --- live changes ---------------------------------------------------------------------------------
LIVE_KEYS = ("controller.k", "controller.epsilon", "controller.d_max", "controller.gamma",
             "trajectory.amplitude_um", "trajectory.frequency_hz", "trajectory.offset_um")


def validate_live(cfg: Config, changes: Mapping[str, Any], reference: Config | None = None) -> dict[str, Any]:
    """Check a live change of gains or trajectory against the configured bounds.

    `cfg` is the configuration in force now; Γ ratios are taken against `reference` (the
    configuration the job started with; default `cfg`) so repeated changes cannot ratchet.

    Returns the normalised changes; raises ConfigError naming the key and the allowed range.
    Nothing is applied when any key is refused.
    """
    if not changes:
        raise ConfigError("empty live change: give one or more of " + ", ".join(LIVE_KEYS))
    out: dict[str, Any] = {}
    for key in changes:
        if key not in LIVE_KEYS:
            raise ConfigError(f"'{key}' cannot be changed live; allowed: {', '.join(LIVE_KEYS)}")
    trial = config_to_dict(cfg)
    for key, value in changes.items():
        _set_dotted(trial, key, value)
    sources = {k: "live change" for k in changes}
    new = _build(Config, trial, "", sources)   # types and static ranges
    c, b = new.controller, cfg.controller.live_bounds
    for name in ("k", "epsilon", "d_max"):
        key = f"controller.{name}"
        if key in changes:
            lo, hi = getattr(b, name)
            v = getattr(c, name)
            if not lo <= v <= hi:
                raise ConfigError(f"live change '{key}': {_num(v)} is outside the controller's bounds; allowed "
                                  f"[{_num(lo)}, {_num(hi)}] (controller.live_bounds.{name})")
            out[key] = v
    if "controller.gamma" in changes:
        g0, g = (reference or cfg).controller.gamma or [], c.gamma or []
        if len(g) != len(g0):
            raise ConfigError(f"live change 'controller.gamma': needs {len(g0)} entries, got {len(g)}")
        lo, hi = b.gamma_scale
        for i, (a, a0) in enumerate(zip(g, g0)):
            if a0 == 0.0 and a != 0.0 or a0 != 0.0 and not lo <= a / a0 <= hi:
                raise ConfigError(f"live change 'controller.gamma[{i}]': {_num(a)} is outside the controller's "
                                  f"bounds; allowed [{_num(lo * a0)}, {_num(hi * a0)}] "
                                  f"({_num(lo)}..{_num(hi)} × the configured {_num(a0)})")
        out["controller.gamma"] = g
    tkeys = [k for k in changes if k.startswith("trajectory.")]
    if tkeys:
        t = new.trajectory
        if trajectory_peak_um(t) is None:
            raise ConfigError(f"live change '{tkeys[0]}': trajectory.kind {_fmt(t.kind)} has a fixed shape; "
                              "live trajectory changes need kind sine, pseudo_triangle or square")
        if t.frequency_hz > b.max_frequency_hz:
            raise ConfigError(f"live change 'trajectory.frequency_hz': {_num(t.frequency_hz)} Hz is outside the "
                              f"controller's bounds; allowed (0, {_num(b.max_frequency_hz)}] "
                              "(controller.live_bounds.max_frequency_hz)")
        try:
            _check_trajectory(new, sources)
        except ConfigError as exc:
            raise ConfigError(f"live change refused: {exc}") from None
        for k in tkeys:
            out[k] = getattr(t, k.split(".", 1)[1])
    return out


def apply_live(cfg: Config, changes: Mapping[str, Any]) -> Config:
    """A copy of `cfg` with already validated live changes applied."""
    new = copy.deepcopy(cfg)
    for key, value in changes.items():
        section, name = key.split(".", 1)
        setattr(getattr(new, section), name, copy.deepcopy(value))
    return new


# --- printing -----------------------------------------------------------------------------------
def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The configuration as plain TOML-able data (None values left out)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = config_to_dict(v)
        elif v is not None:
            out[f.name] = list(v) if isinstance(v, list) else v
    return out


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def config_to_toml(cfg: Config, *, comments: bool = True) -> str:
    """The effective configuration as TOML text that :func:`load_config` reads back unchanged."""
    lines: list[str] = []

    def section(obj: Any, name: str) -> None:
        lines.append(f"[{name}]")
        doc = [ln.strip() for ln in (type(obj).__doc__ or "").strip().splitlines()]
        subs = []
        if comments and doc:
            lines[len(lines) - 1:len(lines) - 1] = [f"# {ln}" for ln in doc if ln]
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                subs.append((v, f"{name}.{f.name}"))
                continue
            if v is None:
                continue
            text = f"{f.name} = {_toml_value(v)}"
            if comments and f.metadata.get("doc"):
                m = f.metadata
                allowed = (" — one of " + ", ".join(m["choices"]) if m["choices"] else
                           " — " + _range_text(m["lo"], m["hi"], m["lo_open"]) if m["lo"] is not None else "")
                text = f"{text:<40} # {m['doc']}{allowed}"
            lines.append(text)
        lines.append("")
        for v, n in subs:
            section(v, n)

    for f in dataclasses.fields(cfg):
        section(getattr(cfg, f.name), f.name)
    return "\n".join(lines).rstrip() + "\n"


def describe_keys() -> list[tuple[str, str, str]]:
    """(dotted key, default, description) of every key, for `piezo-hil config --keys` and the docs."""
    out: list[tuple[str, str, str]] = []

    def walk(cls: type, prefix: str) -> None:
        hints = _hints(cls)
        inst = cls()
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                walk(hints[f.name], f"{prefix}{f.name}.")
                continue
            v = getattr(inst, f.name)
            m = f.metadata
            allowed = ("one of " + ", ".join(m["choices"]) if m["choices"] else
                       _range_text(m["lo"], m["hi"], m["lo_open"]))
            desc = m.get("doc", "") + (f"; {allowed}" if allowed else "") + ("; live" if m.get("live") else "")
            out.append((f"{prefix}{f.name}", "(by type)" if v is None else _toml_value(v), desc))

    walk(Config, "")
    return out
