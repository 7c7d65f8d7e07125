"""θ̂4(0) from the start point (ARCConfig.theta4_at_rest): the design model starts at rest."""

from __future__ import annotations

import pytest

from piezo_hil.control.arc import ARC, ARCConfig, Ref

FS = 50_000


@pytest.mark.parametrize("y0, u0", [(-0.5, 0.0), (-3.06, -2.0), (1.0, 0.4)])
def test_first_tick_at_rest_moves_nothing(y0: float, u0: float) -> None:
    cfg = ARCConfig.thesis_ch3().with_(theta4_at_rest=True)
    c = ARC(cfg)
    c.reset(y0, u0)
    t = c.theta
    assert t[3] == pytest.approx(max(-600.0, min(600.0, t[1] * y0 - t[2] * u0)))
    c.step(y0, Ref(y0, 0.0, 0.0), 1 / FS)
    if abs(t[1] * y0 - t[2] * u0) < 600.0:         # inside the bounds: exactly at rest
        assert abs(c.terms["v"]) < 1e-9
        assert c.u_v == pytest.approx(u0, abs=1e-12)


def test_without_it_theta4_starts_at_theta0_and_the_input_is_kicked() -> None:
    c = ARC(ARCConfig.thesis_ch3())
    c.reset(-0.5, 0.0)
    assert c.theta[3] == 0.0
    c.step(-0.5, Ref(-0.5, 0.0, 0.0), 1 / FS)
    assert c.terms["v"] == pytest.approx(600.0 * -0.5)   # va = θ2 y0 - θ3 u0 - θ4 = -300 V/s


def test_the_option_survives_a_saved_config(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from piezo_hil.identification.dynamics import load_controller_config, save_controller_config

    cfg = ARCConfig.thesis_ch3().with_(theta4_at_rest=True)
    got, _ = load_controller_config(save_controller_config(tmp_path / "c.json", cfg))
    assert got == cfg and got.theta4_at_rest is True


def test_the_option_must_be_a_bool() -> None:
    from piezo_hil.errors import ConfigError

    with pytest.raises(ConfigError, match="theta4_at_rest"):
        ARCConfig.thesis_ch3().with_(theta4_at_rest=1.0)
