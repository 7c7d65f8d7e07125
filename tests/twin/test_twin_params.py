"""Twin parameter files: the bundled bench loads; bad keys and values are refused by name."""

from __future__ import annotations

import copy
import tomllib
from importlib import resources
from pathlib import Path

import pytest

from firmware_sim.params import FORMAT_VERSION, TwinParamError, load_twin_params, parse_twin_params


def _doc() -> dict:
    text = resources.files("firmware_sim").joinpath("twins", "p753_e501.toml").read_text()
    return tomllib.loads(text)


def test_bundled_bench_loads_by_name_and_by_path(tmp_path: Path) -> None:
    p = load_twin_params("p753_e501")
    assert p.format == FORMAT_VERSION and p.name == "p753_e501" and p.revision
    assert p.amplifier.gain == 10.0 and p.adc.bits == 16
    f = tmp_path / "other.toml"
    f.write_text(resources.files("firmware_sim").joinpath("twins", "p753_e501.toml").read_text())
    assert load_twin_params(f) == p


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d["sensor"].__setitem__("noise_sigma", 1.0), "sensor.noise_sigma"),
    (lambda d: d.__setitem__("extra", 1), "'extra'"),
    (lambda d: d["amplifier"].pop("gain"), "amplifier.gain"),
    (lambda d: d.pop("mechanics"), "'mechanics'"),
    (lambda d: d["dac"].__setitem__("bits", 40), "dac.bits"),
    (lambda d: d["amplifier"].__setitem__("bandwidth_hz", -5.0), "amplifier.bandwidth_hz"),
    (lambda d: d["mechanics"].__setitem__("mode_hz", [5100.0, "x"]), "mechanics.mode_hz"),
    (lambda d: d["relaxation"].__setitem__("weight", [0.5, 0.5, 0.5, 0.0, 0.0, 0.0]), "relaxation.weight"),
    (lambda d: d["mechanics"].__setitem__("damping", [0.02]), "mechanics"),
    (lambda d: d["adc"].__setitem__("v_max", -20.0), "adc.v_max"),
    (lambda d: d.__setitem__("format", 99), "format"),
    (lambda d: d["dac"].__setitem__("bits", 16.5), "dac.bits"),
])
def test_bad_file_is_refused_naming_the_key(mutate, needle: str) -> None:
    d = copy.deepcopy(_doc())
    mutate(d)
    with pytest.raises(TwinParamError, match=None) as exc:
        parse_twin_params(d, "bench.toml")
    assert needle in str(exc.value)
    assert "bench.toml" in str(exc.value)


def test_unknown_bundled_name_and_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(TwinParamError, match="no_such_bench"):
        load_twin_params("no_such_bench")
    bad = tmp_path / "bad.toml"
    bad.write_text("format = = 1\n")
    with pytest.raises(TwinParamError, match="not valid TOML"):
        load_twin_params(bad)


def test_preisach_plane_must_cover_the_amplifier_rails() -> None:
    d = copy.deepcopy(_doc())
    d["hysteresis"]["v_max"] = 100.0
    with pytest.raises(TwinParamError, match="hysteresis.v_min"):
        parse_twin_params(d)


def test_preisach_terms_need_one_value_of_each_kind_and_a_non_negative_density() -> None:
    d = copy.deepcopy(_doc())
    d["hysteresis"]["term_shoulder"] = d["hysteresis"]["term_shoulder"][:1]
    with pytest.raises(TwinParamError, match="term_shoulder must have the same length"):
        parse_twin_params(d)
    for key, bad in (("term_density_um_per_v2", -1e-4), ("term_shoulder", -0.5)):
        d = copy.deepcopy(_doc())
        d["hysteresis"][key] = [bad] + d["hysteresis"][key][1:]
        with pytest.raises(TwinParamError, match=f"hysteresis.{key}"):
            parse_twin_params(d)
