"""Calibration suite: the twin reproduces every numbered target of the bench facts sheet.

Each test drives the twin with the thesis's own input and measures the output the way the
thesis did (ADC codes converted with the handshake calibration). Tolerances, written down:

  target 1  saturation onset on the initialisation ramp at 7.5 V ± 0.3 V; reading stays at 12 µm
  target 2  major-loop ends -3 µm and 11 µm ± 0.5 µm; hysteresis 14 ± 2 % of range; the midline
            of the loop is concave (slope in the top third < 0.85 × slope in the bottom third)
  target 3  after nested minor loops, the output rejoins the parent branch: within 15 nm (0.1 %
            of the range) just past the reversal point and within the noise band (±3.6 nm) from
            1.5 V past it (the 10 s and 100 s creep terms remember the loop's timing for a while;
            the Preisach operator itself wipes out exactly, see test_twin_components.py)
  target 4  first 5 ms (notched like §3.2.2): fractions 0.82 ± 0.05, time constants ±25 %;
            the step keeps drifting (> 2 % of the step from 10 ms to 20 s) and ends within 2 % of
            the step height of the 0.1 V/s ramp's level at 2 V; log creep γ in 0.01–0.02
  target 5  4 Vpp triangles at 0.1, 1, 10 V/s from one state: peak output at 2 V ordered by rate,
            the 10 V/s loop at least 0.1 µm below the 0.1 V/s loop at 2 V
  target 6  sine sweeps at offsets -1, 0, 2, 3 V: resonance peaks at 5.1 and 5.8 kHz ± 3 %;
            below 300 Hz gain and phase the same at all offsets (± 8 %, ± 3°), gain at 300 Hz
            within 25 % of 10 Hz and phase lag at 300 Hz under 35° (see docs/twin.md: the 0.82 /
            0.18 step fit of target 4 fixes this lag; the thesis calls it negligible)
  noise     ±3.6 nm read as 3σ: measured σ 1.2 nm ± 20 %

Long ramps run at 2 kHz: the twin's discretisation is exact at any rate, and the 0.1 V/s
inputs carry nothing near the modes. The step fit and the sweeps run at 50 kHz.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.optimize import curve_fit
from scipy.signal import filtfilt, find_peaks, iirnotch

from firmware_sim import experiments as ex
from firmware_sim.twin import Twin, load_twin_params

P = load_twin_params("p753_e501")
FS_SLOW = 2_000.0
FS_FAST = 50_000.0


@pytest.fixture(scope="module")
def initialised() -> tuple[Twin, ex.Record]:
    tw = Twin(P, FS_SLOW, seed=21)
    rec = ex.initialise(tw)
    return tw, rec


def _fresh(initialised: tuple[Twin, ex.Record]) -> Twin:
    return copy.deepcopy(initialised[0])


def test_target1_initialisation_saturates_above_7_5_v(initialised) -> None:
    _, rec = initialised
    up = rec.u_v[1:] > rec.u_v[:-1]
    first = rec.u_v[np.argmax(rec.saturated)]
    assert abs(first - 7.5) <= 0.3
    cal = initialised[0].calibration
    assert np.all(rec.y_um[rec.saturated] >= cal.y_max_um - 1e-9)
    # on the way up the reading saturates only beyond ~7.5 V and then stays saturated to 10 V
    n_up = int(np.argmax(rec.u_v)) + 1
    assert not rec.saturated[:n_up][rec.u_v[:n_up] < 7.2].any()
    assert rec.saturated[:n_up][rec.u_v[:n_up] > 7.8].all()
    assert rec.true_um.max() > 14.0  # the actuator moves beyond what the ADC reports
    assert up[: n_up - 1].all()
    assert not rec.saturated[-int(10 * FS_SLOW):].any()  # back inside the range at -2 V


def _loop(tw: Twin) -> tuple[np.ndarray, np.ndarray, np.ndarray, ex.Record, ex.Record]:
    up, down = ex.major_loop(tw)
    grid = np.linspace(-1.9, 6.9, 89)
    ya = ex.bin_branch(up.u_v, up.y_um, grid, 0.1)
    yd = ex.bin_branch(down.u_v, down.y_um, grid, 0.1)
    return grid, ya, yd, up, down


def test_target2_major_loop(initialised) -> None:
    grid, ya, yd, up, down = _loop(_fresh(initialised))
    n = int(FS_SLOW * 0.5)
    y_lo, y_hi = up.y_um[:n].mean(), up.y_um[-n:].mean()
    assert abs(y_lo + 3.0) <= 0.5 and abs(y_hi - 11.0) <= 0.5
    assert not up.saturated.any()
    hyst = np.max(yd - ya) / (y_hi - y_lo)
    assert 0.12 <= hyst <= 0.16
    mid = 0.5 * (ya + yd)
    slope = np.gradient(mid, grid)
    third = grid.size // 3
    assert slope[-third:].mean() < 0.85 * slope[:third].mean()  # warps right toward the top


def test_target3_minor_loops_are_wiped_out(initialised) -> None:
    fs = FS_SLOW
    a, b = _fresh(initialised), _fresh(initialised)
    # a: -2 -> 3 -> 1 -> 2.5 -> 1.8 -> 6 (nested minor loops); b: -2 -> 6 straight
    ra = ex.run(a, ex.ramp_path([3.0, 1.0, 2.5, 1.8, 3.0], ex.RATE, fs, -2.0))
    rb = ex.run(b, ex.ramp_path([3.0], ex.RATE, fs, -2.0))
    ua = ex.run(a, ex.ramp_path([6.0], ex.RATE, fs, 3.0))
    ub = ex.run(b, ex.ramp_path([6.0], ex.RATE, fs, 3.0))
    grid = np.linspace(3.1, 5.9, 29)
    ya = ex.bin_branch(ua.u_v, ua.y_um, grid, 0.1)
    yb = ex.bin_branch(ub.u_v, ub.y_um, grid, 0.1)
    diff = np.abs(ya - yb)
    assert diff[0] < 0.015  # just past the reversal point: the slow creep terms remember a little
    assert np.all(diff[grid >= 4.5] < 0.0036)  # 1.5 V past it: within the noise band
    # the minor loops were real loops (much wider than the noise)
    down = ex.bin_branch(ra.u_v[: int(70 * fs)], ra.y_um[: int(70 * fs)], np.array([2.0]), 0.1)
    mono = ex.bin_branch(rb.u_v, rb.y_um, np.array([2.0]), 0.1)
    assert abs(down[0] - mono[0]) > 0.1
    assert a.preisach.depth == b.preisach.depth


def _step_model(t, k, b, t1, t2, td):
    tt = np.clip(t - td, 0.0, None)
    return k * (b * (1 - np.exp(-tt / t1)) + (1 - b) * (1 - np.exp(-tt / t2)))


def test_target4_step_first_5_ms_fit() -> None:
    fs = FS_FAST
    tw = Twin(P, fs, seed=4)
    pre = ex.run(tw, ex.hold(0.0, 0.05, fs))
    rec = ex.run(tw, ex.hold(2.0, 0.01, fs))
    y0 = pre.y_um[-1000:].mean()
    y = np.concatenate([pre.y_um, rec.y_um]) - y0
    for f0 in (5100.0, 5800.0):  # remove the resonance like the thesis (second-order notches)
        b, a = iirnotch(f0, 5.0, fs)
        y = filtfilt(b, a, y)
    n5 = int(0.005 * fs)
    t = rec.t_s[:n5] - pre.t_s[-1]
    yy = y[pre.y_um.size: pre.y_um.size + n5]
    p, _ = curve_fit(_step_model, t, yy, p0=[3.0, 0.8, 2e-4, 2e-3, 1e-4],
                     bounds=([0, 0, 1e-5, 5e-4, 0], [20, 1, 2e-3, 2e-2, 5e-4]))
    k, frac, t1, t2, td = p
    assert abs(frac - 0.82) <= 0.05
    assert abs(t1 / 0.000152 - 1) <= 0.25
    assert abs(t2 / 0.00236 - 1) <= 0.25
    assert 0.5e-4 <= td <= 2e-4  # flat start: sampling, sensor and amplifier delay (§3.2.2)


def test_target4_step_creeps_to_the_ramp_level(initialised) -> None:
    fs = FS_SLOW
    tw = _fresh(initialised)
    ex.run(tw, np.concatenate([ex.ramp_path([0.0], ex.RATE, fs, -2.0), ex.hold(0.0, 10.0, fs)]))
    s, r = copy.deepcopy(tw), copy.deepcopy(tw)
    y_before = ex.run(s, ex.hold(0.0, 0.5, fs)).y_um.mean()
    ex.run(r, ex.hold(0.0, 0.5, fs))
    step = ex.run(s, ex.hold(2.0, 20.0, fs))
    ramp = ex.run(r, ex.ramp_path([2.0], ex.RATE, fs, 0.0))
    t = step.t_s - step.t_s[0] + 1 / fs
    n = int(0.5 * fs)
    height = step.y_um[-n:].mean() - y_before
    assert height > 2.0
    i10ms = int(0.01 * fs)
    early = step.y_um[i10ms - 5: i10ms + 5].mean()
    assert step.y_um[-n:].mean() - early > 0.02 * height  # keeps drifting for 10-20 s
    y_ramp = ramp.y_um[-int(0.1 * fs):].mean()
    assert abs(step.y_um[-n:].mean() - y_ramp) < 0.02 * height
    # logarithmic creep law over 0.1 s .. 20 s (PI): ΔL(t) = ΔL(0.1 s)(1 + γ log10(t/0.1 s))
    sel = t >= 0.1
    dl = step.y_um[sel] - y_before
    x = np.log10(t[sel] / 0.1)
    slope, icpt = np.polyfit(x, dl, 1)
    gamma = slope / icpt
    assert 0.01 <= gamma <= 0.02


def test_target5_rate_dependent_triangles(initialised) -> None:
    peaks = {}
    for rate, periods in ((0.1, 1), (1.0, 3), (10.0, 10)):
        tw = _fresh(initialised)
        rec = ex.triangle(tw, -2.0, 2.0, rate, periods)
        period_n = int(round(8.0 / rate * FS_SLOW))
        first = rec.y_um[:period_n]
        i_top = np.argmax(rec.u_v[:period_n])
        w = max(1, int(0.002 * FS_SLOW))
        peaks[rate] = first[max(0, i_top - w): i_top + w + 1].mean()
        if rate == 10.0:
            last = rec.y_um[-period_n:]
            j = np.argmax(rec.u_v[-period_n:])
            later = last[max(0, j - w): j + w + 1].mean()
            assert later - peaks[rate] > 0.02  # the fast loop drifts over the periods
    assert peaks[0.1] > peaks[1.0] > peaks[10.0]
    assert peaks[0.1] - peaks[10.0] > 0.1


def _lockin(tw: Twin, off: float, f: float, amp: float) -> complex:
    fs = tw.sample_rate_hz
    n_per = fs / f
    cycles = max(4, int(np.ceil(0.02 * f)))
    n = int(round(cycles * n_per))
    t = np.arange(n) / fs
    u = off + amp * np.sin(2 * np.pi * f * t)
    ex.run(tw, u)  # settle
    rec = ex.run(tw, off + amp * np.sin(2 * np.pi * f * (t + n / fs)))
    tt = t + n / fs
    y = rec.y_um - np.polyval(np.polyfit(tt, rec.y_um, 1), tt)
    ref = np.exp(-2j * np.pi * f * tt)
    return 2 * np.mean(y * ref) / (amp * -1j)  # relative to the input sine


def _bring_to(tw: Twin, off: float) -> None:
    fs = tw.sample_rate_hz
    ex.run(tw, np.concatenate([ex.ramp_path([off], 10.0, fs, 0.0), ex.hold(off, 0.5, fs)]))


def test_target6_small_signal_frequency_response() -> None:
    fs = FS_FAST
    low = {}
    for off in (-1.0, 0.0, 2.0, 3.0):
        tw = Twin(P, fs, seed=8)
        _bring_to(tw, off)
        amp = 0.03  # V: about 40 nm of output, as in §3.2.2
        h10 = _lockin(tw, off, 10.0, amp)
        h300 = _lockin(tw, off, 300.0, amp)
        low[off] = (h10, h300)
        assert abs(abs(h300) / abs(h10) - 1) < 0.25
        assert -np.degrees(np.angle(h300)) < 35.0
        # swept sine 0 -> 12.8 kHz (§3.2.2), transfer estimate Y/U
        T = 2.0
        n = int(T * fs)
        t = np.arange(n) / fs
        u = off + amp * np.sin(2 * np.pi * (12_800.0 / (2 * T)) * t ** 2)
        rec = ex.run(tw, u)
        y = rec.y_um - np.polyval(np.polyfit(t, rec.y_um, 2), t)
        f = np.fft.rfftfreq(n, 1 / fs)
        h = np.fft.rfft(y) / np.fft.rfft(u - off)
        edges = np.arange(4000.0, 7000.0, 25.0)
        g = np.array([np.abs(h[(f >= e) & (f < e + 25.0)].mean()) for e in edges])
        pk, _ = find_peaks(g)
        top2 = np.sort(edges[pk[np.argsort(g[pk])[-2:]]] + 12.5)
        assert abs(top2[0] / 5100.0 - 1) <= 0.03 and abs(top2[1] / 5800.0 - 1) <= 0.03
    g10 = np.array([abs(v[0]) for v in low.values()])
    g300 = np.array([abs(v[1]) for v in low.values()])
    ph300 = np.array([np.degrees(np.angle(v[1])) for v in low.values()])
    assert g10.max() / g10.min() < 1.08 and g300.max() / g300.min() < 1.08
    assert ph300.max() - ph300.min() < 3.0


def test_sensor_noise_level() -> None:
    fs = FS_FAST
    tw = Twin(P, fs, seed=9)
    ex.run(tw, ex.hold(0.0, 0.2, fs))
    rec = ex.run(tw, ex.hold(0.0, 0.5, fs))
    t = rec.t_s
    resid = rec.y_um - np.polyval(np.polyfit(t, rec.y_um, 2), t)
    sigma_nm = resid.std() * 1e3
    assert abs(sigma_nm / 1.2 - 1) <= 0.2
    assert np.percentile(np.abs(resid), 99.7) * 1e3 == pytest.approx(3.6, rel=0.2)
