"""Reconfiguring the bridge to another sample rate keeps the stage's hysteresis state."""

from __future__ import annotations

import numpy as np

from piezo_hil.hal import open_bridge
from piezo_hil.hal.base import BridgeConfig


def _excursion_then_hold(rate_hz: int, hold_rate_hz: int) -> float:
    """Ramp 0 -> 6 -> 1 V at 5 V/s at ``rate_hz``, then hold 1 V for 50 ms at ``hold_rate_hz``."""
    b = open_bridge("twin://?seed=2")
    try:
        b.configure(BridgeConfig(sample_rate_hz=rate_hz, u_min_v=-2.0, u_max_v=10.0, safe_v=1.0))
        b.arm()
        n = int(6.0 / 5.0 * rate_hz)
        b.stream(np.concatenate([np.linspace(0.0, 6.0, n), np.linspace(6.0, 1.0, n)]))
        b.disarm()
        b.configure(BridgeConfig(sample_rate_hz=hold_rate_hz, u_min_v=-2.0, u_max_v=10.0, safe_v=1.0))
        b.arm()
        res = b.stream(np.full(hold_rate_hz // 20, 1.0))
        b.disarm()
        return float(np.mean(res.y_um[-200:]))
    finally:
        b.close()


def test_reconfigured_rate_keeps_the_descending_branch() -> None:
    same = _excursion_then_hold(20_000, 20_000)
    changed = _excursion_then_hold(10_000, 20_000)
    # a stage that forgot its 6 V excursion would sit on the virgin curve, far below
    b = open_bridge("twin://?seed=2")
    try:
        b.configure(BridgeConfig(sample_rate_hz=20_000, u_min_v=-2.0, u_max_v=10.0, safe_v=1.0))
        b.arm()
        virgin = float(np.mean(b.stream(np.full(1_000, 1.0)).y_um[-200:]))
        b.disarm()
    finally:
        b.close()
    assert same - virgin > 0.3
    assert abs(changed - same) < 0.02
