"""Identification of the extended Dahl model from an outer loop (thesis §2.4)."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.errors import ConfigError, DataError
from piezo_hil.identification.hysteresis import (
    fit_derivative, fit_outer_loop, fit_varpro, load_loop_csv, outer_loop, parameter_errors,
    synthetic_loop)
from piezo_hil.models.dahl import THESIS_PARAMS, DahlModel, DahlParams, load_model, save_model

OFFSET = DahlParams(k=1.961, sigma=0.356, h=THESIS_PARAMS.h, u0=-2.0, y0=-3.0)   # not centred on zero
STACK = DahlParams(k=0.1, sigma=0.25, h=(25.0, 0.05, 1e-3, 2e-5), u0=-150.0, y0=-14.0)  # bipolar ±150 V


def pct(fit: DahlParams, true: DahlParams, keys: tuple[str, ...] = ("k", "sigma", "h1")) -> dict[str, float]:
    e = parameter_errors(fit, true)
    return {k: 100 * abs(e[k]) for k in keys}


def outer_loop_error_pct(fit: DahlParams, true: DahlParams, top_v: float) -> float:
    """Max difference of the predicted outer loops u(y), in % of the input span."""
    clean = synthetic_loop(true, top_v, n=2000)
    mf, mt = DahlModel(fit), DahlModel(true)
    mf.reset_initialised(clean.y_um[0])
    mt.reset_initialised(clean.y_um[0])
    return float(100 * np.max(np.abs(mf.input_v(clean.y_um) - mt.input_v(clean.y_um))) / np.ptp(clean.u_v))


@pytest.mark.parametrize("true, top", [(THESIS_PARAMS, 9.0), (OFFSET, 7.0), (STACK, 150.0)],
                         ids=["thesis", "off-centre", "bipolar-stack"])
def test_fit_both_methods_recover_a_clean_loop(true: DahlParams, top: float) -> None:
    loop = synthetic_loop(true, top, n=6_000)
    vp = fit_varpro(loop)
    assert max(pct(vp.params, true, ("k", "sigma", "h1", "h2", "h3", "h4")).values()) < 0.1
    der = fit_derivative(loop)
    assert max(pct(der.params, true).values()) < 1.0
    assert vp.hysteresis_before_pct > 7.0 and vp.hysteresis_after_pct < 0.1
    assert der.hysteresis_after_pct < 0.3


@pytest.mark.parametrize("true, top, seed", [(THESIS_PARAMS, 9.0, 11), (OFFSET, 7.0, 12), (STACK, 150.0, 13)],
                         ids=["thesis", "off-centre", "bipolar-stack"])
def test_fit_varpro_recovers_parameters_within_2pct_from_a_noisy_loop(true: DahlParams, top: float,
                                                                      seed: int) -> None:
    # 200k samples: a 0.1 V/s loop of 90 s each way recorded at about 1.1 kHz, 0.1 µm rms noise
    loop = synthetic_loop(true, top, n=200_000, noise_um=0.1, seed=seed)
    res = fit_varpro(loop)
    errs = pct(res.params, true)
    assert max(errs.values()) < 2.0, errs
    assert outer_loop_error_pct(res.params, true, top) < 0.5
    assert res.hysteresis_after_pct < 1.0 < res.hysteresis_before_pct
    assert abs(res.rms_residual_um - 0.1) < 0.005    # the residual is the sensor noise, nothing else


def test_fit_derivative_degrades_with_noise_where_varpro_does_not() -> None:
    """σ error of eq. 2.13 vs noise: fine on clean data, ~2-3 % at the bench's 3 nm, useless from 30 nm."""
    sigma_err = {}
    for noise in (0.0, 0.003, 0.01, 0.03, 0.1):
        loop = synthetic_loop(THESIS_PARAMS, 9.0, n=20_000, noise_um=noise, seed=7)
        try:
            sigma_err[noise] = pct(fit_derivative(loop).params, THESIS_PARAMS)["sigma"]
        except DataError as e:              # eq. 2.13 returns σ <= 0 once the derivatives are noise
            assert "σ" in str(e)
            sigma_err[noise] = float("inf")
        if noise in (0.01, 0.1):  # varpro on the same loops: within its Cramér-Rao spread (σ: 1.9 % rms at 0.1 µm)
            assert pct(fit_varpro(loop).params, THESIS_PARAMS)["sigma"] < (1.0 if noise <= 0.03 else 5.0)
    assert sigma_err[0.0] < 0.5
    assert 1.0 < sigma_err[0.003] < 6.0
    assert sigma_err[0.01] > 10.0
    assert sigma_err[0.03] > 50.0 and sigma_err[0.1] > 50.0


def test_fit_report_names_method_and_quality() -> None:
    res = fit_outer_loop(synthetic_loop(THESIS_PARAMS, 9.0, n=4000), method="derivative")
    d = res.to_dict()
    assert d["method"].startswith("derivative") and d["params"]["k_um_per_v"] == pytest.approx(1.961, rel=0.01)
    assert 12.0 < d["hysteresis_before_pct"] < 14.0
    assert "→" in res.summary()
    with pytest.raises(DataError, match="unknown fit method"):
        fit_outer_loop(synthetic_loop(THESIS_PARAMS, 9.0, n=400), method="magic")


def good_loop(n: int = 400) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lp = synthetic_loop(THESIS_PARAMS, 9.0, n=n)
    return lp.t_s.copy(), lp.u_v.copy(), lp.y_um.copy()


@pytest.mark.parametrize("mutate, message", [
    (lambda t, u, y: (t[:30], u[:30], y[:30]), "too short"),
    (lambda t, u, y: (t[:200], u[:200], y[:200]), "no reversal"),
    (lambda t, u, y: (np.r_[t[:50], t[49], t[51:]], u, y), "not strictly increasing at index 50"),
    (lambda t, u, y: (t, u, np.r_[y[:7], np.nan, y[8:]]), "y_um has 1 NaN/inf sample.*index 7"),
    (lambda t, u, y: (t, u, y * 1e-6), "wrong units .metres"),
    (lambda t, u, y: (t, u, y * 1e3), "wrong units .nm"),
    (lambda t, u, y: (t, u * 1e3, y), "u_v spans"),
    (lambda t, u, y: (t, np.r_[u, u[1:]], np.r_[y, y[1:]]), "different lengths"),
    (lambda t, u, y: (np.r_[t, t[1:] + t[-1]], np.r_[u, u[1:]], np.r_[y, y[1:]]), "3 reversals"),
    (lambda t, u, y: (t, u, -y), "y_um falls while u_v rises"),
], ids=["short", "no-reversal", "time", "nan", "metres", "nm", "millivolts", "lengths", "two-loops", "sign"])
def test_fit_bad_data_says_which(mutate, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(DataError, match=message):
        outer_loop(*mutate(*good_loop()))


def test_fit_accepts_a_leading_descent_and_holds() -> None:
    t, u, y = good_loop()
    # the tail of an initialisation (coming down to the bottom) and a hold there
    t2 = np.r_[np.arange(-40, 0) * 0.1, t]
    u2 = np.r_[np.linspace(1.0, 0.0, 30), np.zeros(10), u]
    y2 = np.r_[np.linspace(0.3, 0.0, 30), np.zeros(10), y]
    lp = outer_loop(t2, u2, y2)
    assert lp.u_v[0] == 0.0 and lp.u_v[lp.i_top] == u.max()
    assert pct(fit_varpro(lp).params, THESIS_PARAMS)["sigma"] < 0.5


def test_fit_from_csv_with_named_columns_and_model_file_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    t, u, y = good_loop(2000)
    f = tmp_path / "loop.csv"
    f.write_text("time,volts,disp_m\n" + "".join(f"{float(a)!r},{float(b)!r},{float(c) * 1e-6!r}\n" for a, b, c in zip(t, u, y)))
    lp = load_loop_csv(f, t_col="time", u_col="volts", y_col="disp_m", y_scale=1e6)
    res = fit_varpro(lp)
    path = save_model(tmp_path / "stage.dahl.json", res.params, meta={"fit": res.to_dict(), "source": lp.source})
    back = load_model(path)
    assert back.params == res.params and back.meta["fit"]["method"] == res.method
    with pytest.raises(DataError, match=r"column\(s\) \['disp_um'\] not in the header"):
        load_loop_csv(f, t_col="time", u_col="volts", y_col="disp_um")
    with pytest.raises(DataError, match="wrong units"):
        load_loop_csv(f, t_col="time", u_col="volts", y_col="disp_m")
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,u_v,y_um\n0,0,0\n1,x,2\n")
    with pytest.raises(DataError, match="line 3, column 'u_v'"):
        load_loop_csv(bad)


def test_model_file_rejects_wrong_format_version_and_keys(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json
    path = save_model(tmp_path / "m.json", THESIS_PARAMS)
    doc = json.loads(path.read_text())
    for change, message in [({"version": 99}, "version"), ({"format": "other"}, "format"),
                            ({"params": {**doc["params"], "kk": 1}}, "unknown key"),
                            ({"params": {**doc["params"], "k_um_per_v": -1.0}}, "must be > 0")]:
        (tmp_path / "x.json").write_text(json.dumps({**doc, **change}))
        with pytest.raises(ConfigError, match=message):
            load_model(tmp_path / "x.json")
    with pytest.raises(ConfigError, match="does not exist"):
        load_model(tmp_path / "none.json")
