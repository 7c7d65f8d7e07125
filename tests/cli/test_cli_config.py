"""The TOML configuration: thesis defaults, validation errors that name the key, overrides, round trip."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from piezo_hil.config import (Config, apply_live, config_to_dict, config_to_toml, describe_keys, load_config,
                              parse_assignment, servo_rate_hz, validate_live)
from piezo_hil.errors import ConfigError


def test_defaults_reproduce_the_thesis_bench() -> None:
    c = load_config()
    assert (c.stage.u_min_v, c.stage.u_max_v, c.stage.amplifier_gain, c.stage.travel_um) == (-2, 10, 10, 12)
    assert c.bridge.url == "twin://"
    assert (c.init.rate_v_per_s, c.init.top_v, c.init.bottom_v, c.init.hold_s) == (0.1, 10, -2, 10)
    assert (c.identify.loop_bottom_v, c.identify.loop_top_v, c.identify.rate_v_per_s) == (-2, 7, 0.1)
    assert (c.identify.poly_order, c.identify.method) == (4, "robust")
    k = c.controller
    assert k.type == "arc" and k.k == 7000 and k.epsilon == 8e10 and k.d_max == 1200          # §3.4.1
    assert k.theta0 == [1.6, 600, 600, 0] and k.gamma == [8, 8e5, 8e5, 1e6]
    assert k.theta_min == [0.9, 180, 220, -600] and k.theta_max == [2.4, 2400, 1670, 600]
    assert k.filter_zeta == 1.0 and math.isclose(k.filter_wn_rad_s, 2 * math.pi * 100)
    assert c.rates.servo_hz == 50_000
    assert (c.trajectory.kind, c.trajectory.amplitude_um, c.trajectory.frequency_hz) == ("sine", 1.2, 100)


def test_harmonic_controller_takes_the_chapter_4_settings() -> None:
    c = load_config(None, {"controller.type": "arc_harmonic_time"})
    k = c.controller
    assert k.harmonics == [1, 3, 5] and k.k == 8000 and k.epsilon == 1e10 and k.d_max == 500    # §4.5.1
    assert k.theta0 == [1.6, 600, 600, 0] + [0] * 6
    assert k.theta_min == [0.9, 180, 220, -500, -500, -500, -500, -500, -50, -50]
    assert k.theta_max == [2.4, 2400, 1670, 500, 500, 500, 500, 500, 50, 50]
    assert k.gamma == [8, 8e5, 8e5] + [2e6] * 7
    assert servo_rate_hz(c) == 10_000 and c.rates.servo_hz == 10_000
    d = load_config(None, {"controller.type": "arc_harmonic_disp"})
    assert d.controller.harmonics == [1] and len(d.controller.theta0 or []) == 6


def test_explicit_values_beat_the_type_defaults(tmp_path: Path) -> None:
    p = tmp_path / "bench.toml"
    p.write_text('[controller]\ntype = "arc_harmonic_time"\nk = 9000\nharmonics = [1, 3]\n'
                 '[rates]\nservo_hz = 20000\n')
    c = load_config(p)
    assert c.controller.k == 9000 and c.controller.epsilon == 1e10 and len(c.controller.theta0 or []) == 8
    assert c.rates.servo_hz == 20_000


def test_effective_config_round_trips_through_toml(tmp_path: Path) -> None:
    c = load_config(None, {"controller.type": "arc_harmonic_time", "trajectory.periods": 7,
                           "recording.rerun": "save", "recording.rerun_target": "x.rrd"})
    text = config_to_toml(c)
    p = tmp_path / "eff.toml"
    p.write_text(text)
    assert load_config(p) == c
    assert "k = 8000.0" in text and "# feedback gain k" in text
    assert load_config(None, config_to_dict(c)) == c


@pytest.mark.parametrize("overrides, needles", [
    ({"controller.kk": 1}, ["'controller.kk'", "allowed in [controller]", "epsilon"]),
    ({"nosuch.key": 1}, ["'nosuch'", "stage, bridge"]),
    ({"controller.k": -5}, ["'controller.k'", "-5 is out of range", "(0, 1e+09]"]),
    ({"controller.k": "fast"}, ["'controller.k'", "must be a number", '"fast"']),
    ({"controller.k": True}, ["'controller.k'", "must be a number"]),
    ({"trajectory.periods": 2.5}, ["'trajectory.periods'", "must be an integer"]),
    ({"controller.type": "lqr"}, ["'controller.type'", '"lqr" is not allowed', "arc_harmonic_time", "smc"]),
    ({"identify.method": "magic"}, ["'identify.method'", "robust, derivative"]),
    ({"recording.mcap": "yes"}, ["'recording.mcap'", "true or false"]),
    ({"controller.harmonics": [1, 2.5]}, ["'controller.harmonics[1]'", "integer"]),
    ({"controller.gamma": 5}, ["'controller.gamma'", "must be a list"]),
    ({"stage": 3}, ["'stage'", "must be a table"]),
    ({"init.top_v": 11}, ["'init.top_v'", "outside the stage limits", "[-2, 10]"]),
    ({"stage.u_max_v": -3}, ["'stage.u_max_v'", "[-2, 12]"]),
    ({"identify.loop_top_v": -2}, ["'identify.loop_top_v'", "above identify.loop_bottom_v"]),
    ({"trajectory.amplitude_um": 6.5}, ["'trajectory.amplitude_um'", "beyond the 12 µm travel", "[0, 6]"]),
    ({"controller.theta0": [1, 2, 3]}, ["'controller.theta0'", "needs 4 entries", '"arc"']),
    ({"controller.theta0": [5, 600, 600, 0]}, ["'controller.theta0[0]'", "[0.9, 2.4]"]),
    ({"controller.type": "arc_harmonic_time", "controller.harmonics": []}, ["'controller.harmonics'",
                                                                             "at least one"]),
    ({"trajectory.kind": "file"}, ["'trajectory.file'", "CSV"]),
    ({"recording.rerun": "save"}, ["'recording.rerun_target'", "file path"]),
    ({"bridge.url": "ttyACM0"}, ["'bridge.url'", "twin://", "/dev/ttyACM0"]),
    ({"controller.live_bounds.k": [5, 1]}, ["'controller.live_bounds.k'", "[lo, hi]"]),
    ({"controller.k": math.inf}, ["'controller.k'", "finite"]),
])
def test_bad_values_name_the_key_and_the_allowed_values(overrides: dict, needles: list[str]) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(None, overrides)
    msg = str(ei.value)
    assert "\n" not in msg
    for n in needles:
        assert n in msg, (n, msg)


def test_file_errors_name_the_file_and_the_key(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[controller]\nk = 7000\nkay = 1\n")
    with pytest.raises(ConfigError, match=r"'controller.kay' \(from .*bad.toml\)"):
        load_config(p)
    p.write_text("[controller\nk = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "missing.toml")


def test_override_on_top_of_a_file_wins_and_is_named(tmp_path: Path) -> None:
    p = tmp_path / "b.toml"
    p.write_text("[controller]\nk = 7500\n")
    assert load_config(p, {"controller.k": 8000}).controller.k == 8000
    with pytest.raises(ConfigError, match=r"'controller.k' \(from override\)"):
        load_config(p, {"controller.k": 0})


def test_command_line_assignments_parse_as_toml_values() -> None:
    assert parse_assignment("controller.k=8000") == ("controller.k", 8000)
    assert parse_assignment("controller.epsilon=1e10") == ("controller.epsilon", 1e10)
    assert parse_assignment("controller.harmonics=[1, 3]") == ("controller.harmonics", [1, 3])
    assert parse_assignment("controller.type=pid") == ("controller.type", "pid")
    assert parse_assignment('bridge.url="socket://127.0.0.1:5000"') == ("bridge.url", "socket://127.0.0.1:5000")
    assert parse_assignment("bridge.url=socket://127.0.0.1:5000") == ("bridge.url", "socket://127.0.0.1:5000")
    assert parse_assignment("recording.mcap=false") == ("recording.mcap", False)
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_assignment("controller.k")


def test_live_changes_inside_bounds_pass_and_outside_are_refused() -> None:
    c = load_config()
    ok = validate_live(c, {"controller.k": 8000, "trajectory.amplitude_um": 2.0, "controller.epsilon": 1e10})
    assert ok == {"controller.k": 8000.0, "trajectory.amplitude_um": 2.0, "controller.epsilon": 1e10}
    c2 = apply_live(c, ok)
    assert c2.controller.k == 8000 and c.controller.k == 7000
    refused = [({"controller.k": 50_000}, "allowed [1000, 20000]"),
               ({"controller.gamma": [8, 8e5, 8e5, 1e9]}, "controller.gamma[3]"),
               ({"controller.gamma": [8, 8e5]}, "needs 4 entries"),
               ({"trajectory.frequency_hz": 900}, "allowed (0, 200]"),
               ({"trajectory.amplitude_um": 6.5}, "beyond the 12 µm travel"),
               ({"controller.theta0": [1.6, 600, 600, 0]}, "cannot be changed live"),
               ({"controller.k": "x"}, "must be a number"),
               ({}, "empty live change")]
    for change, needle in refused:
        with pytest.raises(ConfigError) as ei:
            validate_live(c, change)
        assert needle in str(ei.value), (change, str(ei.value))
    prof = load_config(None, {"trajectory.kind": "profile"})
    with pytest.raises(ConfigError, match="fixed shape"):
        validate_live(prof, {"trajectory.frequency_hz": 10})


def test_bare_device_paths_are_bridge_urls() -> None:
    assert load_config(None, {"bridge.url": "/dev/ttyACM0"}).bridge.url == "/dev/ttyACM0"
    assert load_config(None, {"bridge.url": "twin://?seed=3"}).bridge.url == "twin://?seed=3"


def test_every_key_is_described() -> None:
    keys = describe_keys()
    names = [k for k, _d, _t in keys]
    assert "controller.k" in names and "controller.live_bounds.k" in names and "recording.rerun" in names
    assert all(desc for _k, _d, desc in keys)
    assert isinstance(Config(), Config)
