"""Parameter files of the bench twin: TOML in, validated frozen dataclasses out.

A parameter file describes one bench (DAC, amplifier, stage, sensor, ADC). It is
validated once, on load: an unknown key, a missing key, a wrong type or an
out-of-range value raises :class:`TwinParamError` naming the key
(``section.key``) and what was allowed. ``format`` is the file-format version
this loader understands; ``revision`` is the bench file's own version string.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

FORMAT_VERSION = 1


class TwinParamError(ValueError):
    """A twin parameter file is invalid; the message names the offending key."""


@dataclass(frozen=True)
class DacParams:
    bits: int
    v_min: float  # V at code 0
    v_max: float  # V at code 2**bits (exclusive end of the span)


@dataclass(frozen=True)
class AmplifierParams:
    gain: float  # V/V
    v_out_min: float  # V, output rail
    v_out_max: float  # V, output rail
    bandwidth_hz: float  # small-signal -3 dB, first order
    current_limit_a: float  # peak output current
    load_capacitance_f: float  # actuator capacitance


@dataclass(frozen=True)
class HysteresisParams:
    v_min: float  # V (actuator), lower edge of the Preisach plane
    v_max: float  # V (actuator), upper edge of the Preisach plane
    # Preisach density mu(a, b) = sum_j c_j exp(kappa_j (a + b)) (1 + rho_j r/lambda_j) exp(-r/lambda_j),
    # r = a - b
    term_density_um_per_v2: tuple[float, ...]  # c_j, µm/V², the density on the diagonal at 0 V
    term_skew_per_v: tuple[float, ...]  # kappa_j, 1/V: tilt of the density along the diagonal
    term_decay_v: tuple[float, ...]  # lambda_j, V: decay of the density away from the diagonal
    term_shoulder: tuple[float, ...]  # rho_j >= 0: 0 exponential fall-off, 1 flat at the diagonal
    lattice_um_per_v: tuple[float, ...]  # a_1.. of the anhysteretic polynomial sum a_k V^k
    lattice_instant_fraction: float  # share of the anhysteretic part that does not relax
    offset_um: float  # sensor zero: displacement at the Preisach bottom state and 0 V


@dataclass(frozen=True)
class RelaxationParams:
    tau_s: tuple[float, ...]
    weight: tuple[float, ...]  # sums to 1: the steady state is the static hysteresis


@dataclass(frozen=True)
class MechanicsParams:
    mode_hz: tuple[float, ...]
    damping: tuple[float, ...]
    residue: tuple[float, ...]  # modal participation, sums to 1 (unit DC gain)


@dataclass(frozen=True)
class SensorParams:
    um_per_v: float
    noise_sigma_nm: float
    bandwidth_hz: float  # first-order electronics bandwidth
    delay_s: float  # conversion/transport delay (fractional samples interpolated)


@dataclass(frozen=True)
class AdcParams:
    bits: int
    v_min: float
    v_max: float


@dataclass(frozen=True)
class TwinParams:
    format: int
    name: str
    revision: str
    dac: DacParams
    amplifier: AmplifierParams
    hysteresis: HysteresisParams
    relaxation: RelaxationParams
    mechanics: MechanicsParams
    sensor: SensorParams
    adc: AdcParams


# --- schema: section -> key -> (kind, lo, hi); kind "int", "float", "floats", "str" ---------
_Spec = tuple[str, float, float]
_SCHEMA: dict[str, dict[str, _Spec]] = {
    "dac": {"bits": ("int", 8, 24), "v_min": ("float", -50, 50), "v_max": ("float", -50, 50)},
    "amplifier": {
        "gain": ("float", 0.1, 1000),
        "v_out_min": ("float", -1000, 1000),
        "v_out_max": ("float", -1000, 1000),
        "bandwidth_hz": ("float", 10, 1e6),
        "current_limit_a": ("float", 1e-4, 100),
        "load_capacitance_f": ("float", 1e-10, 1e-3),
    },
    "hysteresis": {
        "v_min": ("float", -1000, 1000),
        "v_max": ("float", -1000, 1000),
        "term_density_um_per_v2": ("floats", 0, 100),
        "term_skew_per_v": ("floats", -0.2, 0.2),
        "term_decay_v": ("floats", 0.1, 1e4),
        "term_shoulder": ("floats", 0, 100),
        "lattice_um_per_v": ("floats", -10, 10),
        "lattice_instant_fraction": ("float", 0, 1),
        "offset_um": ("float", -1000, 1000),
    },
    "relaxation": {"tau_s": ("floats", 1e-7, 1e4), "weight": ("floats", 0, 1)},
    "mechanics": {
        "mode_hz": ("floats", 1, 1e6),
        "damping": ("floats", 1e-4, 2),
        "residue": ("floats", -10, 10),
    },
    "sensor": {
        "um_per_v": ("float", 1e-3, 1e3),
        "noise_sigma_nm": ("float", 0, 1e4),
        "bandwidth_hz": ("float", 10, 1e7),
        "delay_s": ("float", 0, 0.01),
    },
    "adc": {"bits": ("int", 8, 24), "v_min": ("float", -50, 50), "v_max": ("float", -50, 50)},
}
_TOP = {"format", "name", "revision", *_SCHEMA}


def _value(section: str, key: str, raw: Any, spec: _Spec) -> Any:
    kind, lo, hi = spec
    where = f"{section}.{key}"
    if kind == "int":
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise TwinParamError(f"{where}: expected an integer, got {raw!r}")
        vals = [raw]
    elif kind == "float":
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise TwinParamError(f"{where}: expected a number, got {raw!r}")
        vals = [float(raw)]
    else:
        if not isinstance(raw, list) or not raw:
            raise TwinParamError(f"{where}: expected a non-empty list of numbers, got {raw!r}")
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in raw):
            raise TwinParamError(f"{where}: expected a list of numbers, got {raw!r}")
        vals = [float(v) for v in raw]
    for v in vals:
        if not math.isfinite(v) or not lo <= v <= hi:
            raise TwinParamError(f"{where}: value {v!r} is out of range [{lo:g}, {hi:g}]")
    if kind == "int":
        return raw
    if kind == "float":
        return vals[0]
    return tuple(vals)


def _check(cond: bool, where: str, msg: str) -> None:
    if not cond:
        raise TwinParamError(f"{where}: {msg}")


def parse_twin_params(doc: dict[str, Any], source: str = "<dict>") -> TwinParams:
    """Validate a parsed TOML document and build :class:`TwinParams`."""
    try:
        return _parse(doc)
    except TwinParamError as exc:
        raise TwinParamError(f"{source}: {exc}") from None


def _parse(doc: dict[str, Any]) -> TwinParams:
    for key in doc:
        if key not in _TOP:
            raise TwinParamError(f"unknown key {key!r} (allowed: {', '.join(sorted(_TOP))})")
    for key in sorted(_TOP):
        if key not in doc:
            raise TwinParamError(f"missing key {key!r}")
    fmt = doc["format"]
    if fmt != FORMAT_VERSION:
        raise TwinParamError(f"format: version {fmt!r} is not supported (this loader reads {FORMAT_VERSION})")
    for key in ("name", "revision"):
        if not isinstance(doc[key], str) or not doc[key]:
            raise TwinParamError(f"{key}: expected a non-empty string, got {doc[key]!r}")
    sec: dict[str, dict[str, Any]] = {}
    for name, schema in _SCHEMA.items():
        table = doc[name]
        if not isinstance(table, dict):
            raise TwinParamError(f"{name}: expected a table")
        for key in table:
            if key not in schema:
                raise TwinParamError(f"unknown key '{name}.{key}' (allowed: {', '.join(schema)})")
        for key in schema:
            if key not in table:
                raise TwinParamError(f"missing key '{name}.{key}'")
        sec[name] = {k: _value(name, k, table[k], spec) for k, spec in schema.items()}

    d, a, h, r, m, s, c = (sec[n] for n in ("dac", "amplifier", "hysteresis", "relaxation",
                                          "mechanics", "sensor", "adc"))
    _check(d["v_max"] > d["v_min"], "dac.v_max", "must exceed dac.v_min")
    _check(c["v_max"] > c["v_min"], "adc.v_max", "must exceed adc.v_min")
    _check(a["v_out_max"] > a["v_out_min"], "amplifier.v_out_max", "must exceed amplifier.v_out_min")
    _check(h["v_max"] > h["v_min"], "hysteresis.v_max", "must exceed hysteresis.v_min")
    _check(h["v_min"] <= a["v_out_min"] and h["v_max"] >= a["v_out_max"], "hysteresis.v_min",
           "the Preisach plane [v_min, v_max] must cover the amplifier's output range")
    nt = len(h["term_density_um_per_v2"])
    _check(len(h["term_skew_per_v"]) == nt and len(h["term_decay_v"]) == nt and len(h["term_shoulder"]) == nt,
           "hysteresis.term_skew_per_v",
           "term_density_um_per_v2, term_skew_per_v, term_decay_v and term_shoulder must have the same length")
    _check(len(r["weight"]) == len(r["tau_s"]), "relaxation.weight", "must have one weight per tau_s")
    _check(abs(sum(r["weight"]) - 1.0) < 1e-9, "relaxation.weight",
           f"must sum to 1 (sums to {sum(r['weight']):.12g})")
    _check(len(set(r["tau_s"])) == len(r["tau_s"]), "relaxation.tau_s", "time constants must be distinct")
    nm = len(m["mode_hz"])
    _check(len(m["damping"]) == nm and len(m["residue"]) == nm, "mechanics.residue",
           "mode_hz, damping and residue must have the same length")
    _check(abs(sum(m["residue"]) - 1.0) < 1e-9, "mechanics.residue",
           f"must sum to 1 (sums to {sum(m['residue']):.12g})")
    return TwinParams(
        format=fmt, name=doc["name"], revision=doc["revision"],
        dac=DacParams(**d), amplifier=AmplifierParams(**a), hysteresis=HysteresisParams(**h),
        relaxation=RelaxationParams(**r), mechanics=MechanicsParams(**m),
        sensor=SensorParams(**s), adc=AdcParams(**c),
    )


def load_twin_params(name_or_path: str | Path) -> TwinParams:
    """Load a bundled twin by name (``"p753_e501"``) or a TOML file by path."""
    text: str
    source = str(name_or_path)
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise TwinParamError(f"{source}: cannot read twin parameter file ({exc})") from None
    else:
        res = resources.files("firmware_sim").joinpath("twins", f"{name_or_path}.toml")
        if not res.is_file():
            raise TwinParamError(f"unknown twin {source!r}: no bundled twins/{name_or_path}.toml")
        text = res.read_text(encoding="utf-8")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TwinParamError(f"{source}: not valid TOML ({exc})") from None
    return parse_twin_params(doc, source)
