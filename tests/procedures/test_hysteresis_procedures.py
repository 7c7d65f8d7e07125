"""Chapter-2 procedures through the Bridge on the twin: initialise, identify, validate, feedforward.

The twin runs in virtual time. To keep the suite short these tests sweep at 1 V/s
(ten times the thesis's 0.1 V/s); the pseudo-static figures are printed by
scripts/hysteresis_on_twin.py.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest

from piezo_hil.errors import ConfigError, TrajectoryError
from piezo_hil.hal import open_bridge
from piezo_hil.models.dahl import DahlModel, HysteresisState, UnknownStateWarning, load_model
from piezo_hil.procedures._session import OpenLoopSession
from piezo_hil.procedures.feedforward import FeedforwardConfig, run_feedforward
from piezo_hil.procedures.identify import IdentifyConfig, identify, identify_from_file
from piezo_hil.procedures.initialise import InitConfig, initialise
from piezo_hil.procedures.validation import ValidationConfig, experiments, run_experiment

FAST_INIT = InitConfig(rate_v_per_s=1.0, hold_s=2.0)
FAST_ID = IdentifyConfig(rate_v_per_s=1.0, init=FAST_INIT)


class ListRecorder:
    """Keeps what a procedure records, with the Recorder's methods."""

    def __init__(self) -> None:
        self.blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.events: list[tuple[str, str, dict[str, Any]]] = []

    def block(self, t_s: np.ndarray, u_v: np.ndarray, y_um: np.ndarray, y_true_um: Any = None, *a: Any,
              **k: Any) -> None:
        self.blocks.append((np.array(t_s), np.array(u_v), np.array(y_um)))

    def event(self, kind: str, message: str, **fields: Any) -> None:
        self.events.append((kind, message, fields))


@pytest.fixture(scope="module")
def identified() -> Any:
    bridge = open_bridge("twin://?seed=3")
    return bridge, identify(bridge, FAST_ID)


def test_proc_initialise_records_the_full_loop_and_makes_the_state_known() -> None:
    bridge = open_bridge("twin://?seed=1")
    rec, seen = ListRecorder(), []
    model = DahlModel(load_params_like_thesis())
    assert model.state is HysteresisState.UNKNOWN
    res = initialise(bridge, FAST_INIT, model=model, rec=rec, progress=lambda ph, f: seen.append(f))
    u = res.played.u_v
    assert u.max() == pytest.approx(10.0) and u[-1] == pytest.approx(-2.0)
    assert res.duration_s == pytest.approx(12 / 1.0 * 2 + 2.0, abs=0.01)   # -2→10→-2 at 1 V/s, hold 2 s
    assert res.saturated_samples > 0 and res.y_top_um == pytest.approx(12.0, abs=0.01)  # sensor saturates
    assert -3.5 < res.y_bottom_um < -2.5
    assert model.state is HysteresisState.KNOWN and model.y_um == res.y_bottom_um and model.z == 0.0
    assert seen[-1] == 1.0 and all(b >= a for a, b in zip(seen, seen[1:]))
    t = np.concatenate([b[0] for b in rec.blocks])
    assert t.size == u.size and np.all(np.diff(t) > 0)                     # everything recorded, in order
    assert any(k == "state" for k, _, _ in rec.events)
    assert bridge.phase == "configured"                                    # disarmed, holding -2 V


def load_params_like_thesis() -> Any:
    from piezo_hil.models.dahl import THESIS_PARAMS
    return THESIS_PARAMS


def test_proc_model_warns_while_the_state_is_unknown() -> None:
    m = DahlModel(load_params_like_thesis())
    with pytest.warns(UnknownStateWarning, match="full-loop initialisation"):
        m.step(0.1)
    m.reset_initialised()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m.step(0.2)
        m.input_v(np.array([0.3, 0.4]))


def test_proc_identify_from_the_twins_major_loop(identified: Any, tmp_path: Any) -> None:
    bridge, res = identified
    assert res.loop.u_v.min() == pytest.approx(-2.0) and res.loop.u_v.max() == pytest.approx(7.0)
    assert 13.0 < res.loop.range_um < 15.0                                # §2.2.3: about a 14 µm loop
    assert 11.0 < res.fit.hysteresis_before_pct < 16.0                     # §2.5.1: about 14 %
    assert res.fit.hysteresis_after_pct < 1.0
    assert 1.5 < res.fit.params.k < 2.6 and 0.1 < res.fit.params.sigma < 0.6
    # save, load, and the file-based path gives the same model from the same samples
    path = tmp_path / "twin.dahl.json"
    csv = tmp_path / "loop.csv"
    csv.write_text("t,u,y\n" + "".join(f"{float(a)!r},{float(b)!r},{float(c)!r}\n"
                                        for a, b, c in zip(res.loop.t_s, res.loop.u_v, res.loop.y_um)))
    again = identify_from_file(csv, t_col="t", u_col="u", y_col="y", save_to=path)
    loaded = load_model(path)
    assert loaded.params == again.fit.params
    assert again.fit.params.sigma == pytest.approx(res.fit.params.sigma, rel=1e-6)
    assert loaded.meta["fit"]["hysteresis_after_pct"] < 1.0


def test_proc_validation_compensates_reversals_and_shows_unmatched_offset(identified: Any, tmp_path: Any) -> None:
    bridge, res = identified
    cfg = ValidationConfig(rate_v_per_s=1.0, init=FAST_INIT)
    exps = experiments()
    dec = run_experiment(bridge, res.fit.params, exps["decreasing-amplitude"], cfg, out_dir=tmp_path)
    unm = run_experiment(bridge, res.fit.params, exps["unmatched"], cfg, out_dir=tmp_path)
    assert dec.figure is not None and dec.figure.stat().st_size > 10_000
    assert dec.before_pct > 10.0
    # compensation removes most of the hysteresis (the twin's minor loops are not exactly Dahl-shaped)
    assert dec.after_um < dec.before_um / 3
    # without initialisation the model misses the offset until both extremes are reached (§2.5.4)
    assert unm.after_um > 1.5 * dec.after_um
    assert np.count_nonzero(np.diff(np.sign(np.diff(dec.u_v))) != 0) == 9  # 9 reversals: down to 8th order


def test_proc_feedforward_tracks_a_triangle_better_after_initialisation(identified: Any) -> None:
    bridge, res = identified
    cfg = FeedforwardConfig(speeds_um_s=(2.0,), init=FAST_INIT)
    with_init = run_feedforward(bridge, res.fit.params, 2.0, initialise=True, config=cfg)
    without = run_feedforward(bridge, res.fit.params, 2.0, initialise=False, config=cfg)
    assert np.ptp(with_init.y_d_um) == pytest.approx(10.0)
    assert with_init.max_error_um < 0.5 and abs(with_init.slope - 1) < 0.03
    assert without.max_error_um > 1.5 * with_init.max_error_um
    assert without.max_error_um < 2.5                  # bounded by the loop width (§2.5.4)


def test_proc_refuses_bad_configs_and_ranges() -> None:
    with pytest.raises(ConfigError, match="inside the initialisation range"):
        IdentifyConfig(top_v=11.0)
    with pytest.raises(ConfigError, match="bottom_v"):
        InitConfig(bottom_v=5.0, top_v=1.0)
    with pytest.raises(ConfigError, match="unknown validation experiment"):
        from piezo_hil.procedures.validation import validate
        validate(open_bridge("twin://?seed=1"), load_params_like_thesis(), names=("nope",))
    bridge = open_bridge("twin://?seed=1")
    with OpenLoopSession(bridge, u_min_v=-2.0, u_max_v=10.0) as s:
        with pytest.raises(TrajectoryError, match="leaves the allowed range"):
            s.play(np.array([0.0, 11.0]), "too high")


def test_proc_identify_records_to_mcap_and_the_loop_reads_back(tmp_path: Any) -> None:
    import functools

    from piezo_hil.identification.hysteresis import fit_varpro, load_loop_mcap
    from piezo_hil.telemetry.mcap_sink import McapSink
    from piezo_hil.telemetry.publisher import Publisher

    pub = Publisher([functools.partial(McapSink, tmp_path)])
    rec = pub.begin_run("identify", sample_rate_hz=1000)
    res = identify(open_bridge("twin://?seed=4"), FAST_ID, rec=rec)
    summary = rec.close()
    assert summary.lost == 0 and summary.path is not None
    loop = load_loop_mcap(summary.path)
    assert loop.u_v.size == res.loop.u_v.size
    np.testing.assert_array_equal(loop.y_um, res.loop.y_um)
    assert fit_varpro(loop).params == res.fit.params


def test_proc_text_progress_draws_a_bar_per_phase() -> None:
    import io

    from piezo_hil.procedures._session import text_progress
    buf = io.StringIO()
    initialise(open_bridge("twin://?seed=2"), InitConfig(rate_v_per_s=4.0, hold_s=0.5), progress=text_progress(buf))
    text = buf.getvalue()
    assert "full-loop initialisation" in text and "100.0 %" in text and text.endswith("\n")
