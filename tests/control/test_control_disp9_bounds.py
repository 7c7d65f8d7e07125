"""The 9 µm displacement-harmonic row (§4.6.2): the ARC bounds derived from ranges about what was
identified (§3.4.1's way, the issue's "bounds from the physical ranges"), the row factory that uses
them, and the property of the displacement basis that limits one harmonic on a sine."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil import bench
from piezo_hil.control.arc import ARC, ARCConfig
from piezo_hil.control.harmonic import DisplacementHarmonics
from piezo_hil.control.trajectory_filter import TrajectoryFilter
from piezo_hil.errors import ConfigError
from piezo_hil.identification.dynamics import (KU_MARGIN, PhysicalRanges, StepFit, arc_bounds,
                                               ranges_from_identified, theta0_from)
from piezo_hil.models.dahl import THESIS_PARAMS

# the thesis's step (§3.2.2) and the twin's 9 µm loop from -2 V (loop_slope: 1.50 µm/V)
THESIS_FIT = StepFit(gain_um=2.0, fast_fraction=0.82, tau1_s=1.52e-4, tau2_s=2.36e-3, delay_s=1e-4,
                     rms_residual_um=0.0, step_v=2.0)
TWIN_FIT = StepFit(gain_um=3.11, fast_fraction=0.820, tau1_s=1.56e-4, tau2_s=2.44e-3, delay_s=1.03e-4,
                   rms_residual_um=0.015, step_v=2.0)
KU_9UM = 1.50


def test_ranges_about_the_thesis_values_give_back_the_thesis_ranges_and_bounds() -> None:
    r = ranges_from_identified(THESIS_FIT, 0.95, 2.5)     # k_u in the middle of 0.7-1.2, a 2.5 µm loop
    assert r.ku == pytest.approx((0.7, 1.2))
    assert r.b0 == pytest.approx((0.6, 0.9), abs=0.005)
    assert r.tau_s == pytest.approx((1e-3, 5e-3), rel=0.01)
    assert r.offset == pytest.approx(0.25)
    for a, b in zip(arc_bounds(r)[0] + arc_bounds(r)[1], arc_bounds(PhysicalRanges())[0] + arc_bounds(PhysicalRanges())[1]):
        assert a == pytest.approx(b, rel=0.03)


def test_ranges_about_a_steeper_loop_contain_its_theta_where_the_thesis_bounds_do_not() -> None:
    th = theta0_from(TWIN_FIT, KU_9UM)
    lo_t, hi_t = ARCConfig.thesis_ch4((1,)).theta_min, ARCConfig.thesis_ch4((1,)).theta_max
    assert th[0] < lo_t[0]                                 # θ1 = 1/(b0 k_u) = 0.81 < the thesis's 0.9
    lo, hi = arc_bounds(ranges_from_identified(TWIN_FIT, KU_9UM, 9.0))
    assert all(a < t < b for t, a, b in zip(th[:3], lo, hi))
    # the margins are the thesis's: θ1's range spans the same ratio as its 0.9-2.4 (×2.7 ± 10 %)
    assert hi[0] / lo[0] == pytest.approx(arc_bounds(PhysicalRanges())[1][0] / arc_bounds(PhysicalRanges())[0][0],
                                          rel=0.1)
    assert hi[3] == -lo[3] == pytest.approx(0.9 * hi[1])   # offset 0.1 × span, times θ2max


@pytest.mark.parametrize("kw, what", [({"ku_um_per_v": 0.0}, "ku_um_per_v"), ({"span_um": -1.0}, "span_um"),
                                      ({"ku_margin": (1.1, 1.3)}, "ku_margin"),
                                      ({"offset_per_span": -0.1}, "offset_per_span")])
def test_ranges_from_identified_refuses_bad_input_by_name(kw: dict[str, object], what: str) -> None:
    args: dict[str, object] = {"ku_um_per_v": KU_9UM, "span_um": 9.0}
    args.update(kw)
    with pytest.raises(ConfigError, match=what):
        ranges_from_identified(TWIN_FIT, **args)  # type: ignore[arg-type]


class _Bench:
    """Stands in for BenchContext: what was identified, without a twin."""

    params = THESIS_PARAMS

    def step_fit(self) -> StepFit:
        return TWIN_FIT

    def ku(self, rate_hz: int, start_v: float, span_um: float) -> float:
        assert (rate_hz, start_v, span_um) == (10_000, -2.0, 9.0)
        return KU_9UM


def test_identified_displacement_row_starts_inside_bounds_about_the_identified_theta() -> None:
    ctx = bench.RowContext(_Bench(), 10_000, -2.0, 9.0)  # type: ignore[arg-type]
    ctrl = bench.arc_disp_identified(9.0)(ctx)
    assert isinstance(ctrl, ARC) and isinstance(ctrl.basis, DisplacementHarmonics)
    assert ctrl.basis.harmonics == (1,) and ctrl.basis.period_um == 18.0
    cfg = ctrl.cfg
    lo, hi = arc_bounds(ranges_from_identified(TWIN_FIT, KU_9UM, 9.0))
    assert cfg.theta_min[:4] == lo and cfg.theta_max[:4] == hi
    assert cfg.theta0[:3] == pytest.approx(theta0_from(TWIN_FIT, KU_9UM)[:3])   # not clamped: inside
    assert cfg.theta_min[4:] == (-500.0, -500.0) and cfg.theta_max[4:] == (500.0, 500.0)
    assert cfg.theta4_at_rest and cfg.k == 7000.0
    assert cfg.gamma[:3] == pytest.approx(tuple(g * (2.4 / 9.0) ** 2 for g in (8.0, 8e5, 8e5)))
    # the thesis-settings row is untouched
    ref = bench.arc_disp(9.0)(ctx)
    assert ref.cfg.theta_min[:4] == (0.9, 180.0, 220.0, -500.0) and ref.cfg.theta0[:3] == (1.6, 600.0, 600.0)


def _basis_over_a_sine(period_um: float, span_um: float = 9.0, f_hz: float = 100.0, rate_hz: int = 10_000,
                       periods: int = 6) -> np.ndarray:
    """cos, sin of DisplacementHarmonics along the filtered 1 - cos sine, last period (rows: samples)."""
    basis = DisplacementHarmonics(period_um, (1,))
    filt = TrajectoryFilter()
    filt.reset(0.0, 0.0, 0.0, 0.0)
    w, dt, out = 2 * math.pi * f_hz, 1.0 / rate_hz, []
    for i in range(periods * rate_hz // int(f_hz)):
        t = i * dt
        r = filt.step(span_um / 2 * (1 - math.cos(w * t)), span_um / 2 * w * math.sin(w * t),
                      span_um / 2 * w * w * math.cos(w * t), dt)
        out.append(basis.values(r[0], r[1], dt))
    return np.array(out[-rate_hz // int(f_hz):])


def test_first_displacement_harmonic_over_twice_the_span_holds_only_odd_time_harmonics_on_a_sine() -> None:
    """Over one period of y = L/2 (1 - cos ωt), s runs 0 → L → 2L: with period 2L, cos(ω_s s) =
    sin(π/2 cos ωt) and sin(ω_s s) = sign(sin ωt) cos(π/2 cos ωt) hold odd harmonics of ω only (the
    twin's and the Dahl model's 9 µm error has 15-20 nm at 2ω); with period L (= the second
    harmonic of 2L) only even ones."""
    for period, odd in ((18.0, True), (9.0, False)):
        b = _basis_over_a_sine(period)
        spec = np.abs(np.fft.rfft(b, axis=0)) / b.shape[0]
        odd_e = float(np.sum(spec[1:12:2] ** 2))
        even_e = float(np.sum(spec[2:12:2] ** 2))
        small, big = (even_e, odd_e) if odd else (odd_e, even_e)
        assert small < 1e-4 * big, (period, small, big)
