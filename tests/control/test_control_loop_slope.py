"""k_u from a quasi-static loop of the desired span (§3.3.1), and θ̂(0) from it and the step fit."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.errors import ConfigError
from piezo_hil.hal import open_bridge
from piezo_hil.identification.dynamics import StepFit, loop_slope, theta0_from
from piezo_hil.procedures.initialise import InitConfig
from piezo_hil.procedures.track import StartConfig, full_loop_initialise

QUICK_INIT = InitConfig(rate_v_per_s=10.0, hold_s=0.5)
QUICK_START = StartConfig(hold_s=0.2, rate_v_per_s=10.0)


def test_loop_slope_spans_what_was_asked_on_the_twin() -> None:
    b = open_bridge("twin://?seed=3")
    full_loop_initialise(b, QUICK_INIT, QUICK_START, rate_hz=1000)
    small = loop_slope(b, 2.4)
    b.close()
    assert small.y_span_um == pytest.approx(2.4, rel=0.03)
    assert small.ku_um_per_v == pytest.approx(small.y_span_um / small.u_span_v, rel=0.01)
    # Rayleigh-like hysteresis: a larger loop is steeper (its branches bend further)
    b = open_bridge("twin://?seed=3")
    full_loop_initialise(b, QUICK_INIT, QUICK_START, rate_hz=1000)
    large = loop_slope(b, 6.0)
    b.close()
    assert large.ku_um_per_v > small.ku_um_per_v
    assert 0.3 < small.ku_um_per_v < 3.0


def test_loop_slope_refuses_a_span_beyond_the_input_range() -> None:
    b = open_bridge("twin://?seed=3")
    full_loop_initialise(b, QUICK_INIT, QUICK_START, rate_hz=1000)
    with pytest.raises(ConfigError, match="needs more than"):
        loop_slope(b, 40.0)
    with pytest.raises(ConfigError, match="span_um"):
        loop_slope(b, -1.0)
    b.close()


def test_theta0_from_the_thesis_step_and_slope() -> None:
    fit = StepFit(3.0, 0.82, 1.52e-4, 2.36e-3, 1e-4, 0.0, 2.0)
    th = theta0_from(fit, 0.8)
    b0ku = 0.82 * 0.8
    assert np.allclose(th, (1 / b0ku, 1 / (2.36e-3 * b0ku), 1 / (2.36e-3 * 0.82), 0.0))
