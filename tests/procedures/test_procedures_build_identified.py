"""The identified dynamics (§3.2.2 step fit, k_u) reaching the controllers: build.py, the track job's
loading of a saved controller configuration, the benchmark's context and its caches."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from piezo_hil.config import load_config
from piezo_hil.control.arc import ARCConfig, StageDynamicsInverse
from piezo_hil.errors import ConfigError
from piezo_hil.identification.dynamics import (Identification, StepFit, load_controller_config,
                                               save_controller_config, theta0_from, with_identified_theta0)
from piezo_hil.jobs import StageState
from piezo_hil.metrics import noise_floor_nm
from piezo_hil.models.dahl import DahlParams
from piezo_hil.procedures.build import build_controller, build_trajectory

FIT = StepFit(2.4, 0.82, 1.55e-4, 2.4e-3, 1.0e-4, 0.001, 2.0)
KU = 1.2


def _params() -> DahlParams:
    return DahlParams(k=2.226, sigma=0.3525, h=(1.35, 0.00783, -0.000225, 1.03e-05))


def test_arc_dahl_drives_its_model_at_g_d_when_a_step_fit_is_present() -> None:
    cfg = load_config(overrides={"controller.type": "arc_dahl"})
    traj = build_trajectory(cfg)
    plain = build_controller(cfg, traj, _params())
    assert plain.dynamics is None
    ctrl = build_controller(cfg, traj, _params(), Identification(FIT, KU))
    assert isinstance(ctrl.dynamics, StageDynamicsInverse)
    want = StageDynamicsInverse.from_step_fit(FIT)
    assert (ctrl.dynamics.c1, ctrl.dynamics.c2, ctrl.dynamics.c_s) == pytest.approx((want.c1, want.c2, want.c_s))
    # with the hysteresis fed forward the ARC sees the model's slope k: θ̂1(0) = 1/(b0 k)
    assert ctrl.theta[0] == pytest.approx(1.0 / (0.82 * _params().k))
    # the driven feedforward differs from the one at y_d on a moving reference
    for c in (plain, ctrl):
        c.reset(0.0, 0.0)
    ref = (0.5, 700.0, 0.0)
    plain.step(0.0, ref, 2e-5)
    ctrl.step(0.0, ref, 2e-5)
    assert ctrl.terms["u_ff"] != pytest.approx(plain.terms["u_ff"])


@pytest.mark.parametrize("ctype", ["arc", "arc_harmonic_time"])
def test_identified_theta0_replaces_the_thesis_default_only(ctype: str) -> None:
    cfg = load_config(overrides={"controller.type": ctype})
    traj = build_trajectory(cfg)
    ctrl = build_controller(cfg, traj, None, Identification(FIT, KU))
    th = theta0_from(FIT, KU)
    assert ctrl.theta[:3] == pytest.approx(th[:3])
    assert ctrl.theta[3:] == pytest.approx(tuple(cfg.controller.theta0[3:]))
    # a θ̂(0) the user set is kept
    mine = [1.5, 500.0, 500.0, 0.0] + [0.0] * (len(cfg.controller.theta0) - 4)
    cfg2 = load_config(overrides={"controller.type": ctype, "controller.theta0": mine})
    assert build_controller(cfg2, traj, None, Identification(FIT, KU)).theta == pytest.approx(tuple(mine))
    # without a step fit, the thesis's θ̂(0)
    assert build_controller(cfg, traj, None, Identification(None, KU)).theta[:3] == pytest.approx((1.6, 600, 600))


def test_identified_theta0_is_clamped_to_the_bounds() -> None:
    cfg = ARCConfig.thesis_ch3()
    got = with_identified_theta0(cfg, FIT, 3.0)      # a steep loop: θ1 = 0.41 < θ1min = 0.9
    assert got.theta0[0] == cfg.theta_min[0]
    assert got.theta0[3] == cfg.theta0[3]


def test_the_track_job_loads_the_saved_controller_config(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from piezo_hil.procedures.jobs import identification

    path = tmp_path / "controller.json"
    cfg = load_config(overrides={"identify.controller_file": str(path)})
    ctx = SimpleNamespace(state=StageState(), config=cfg)
    assert identification(ctx) is None                    # nothing identified, no file
    save_controller_config(path, ARCConfig.thesis_ch3(), Identification(FIT, KU).as_dict())
    got = identification(ctx)
    assert got == Identification(FIT, KU)
    _, raw = load_controller_config(path)
    raw["step"].pop("tau2_s")
    with pytest.raises(ConfigError, match="tau2_s"):
        Identification.from_dict(raw)
    with pytest.raises(ConfigError, match="ku_um_per_v"):
        Identification.from_dict({"ku_um_per_v": -1.0})
    # what the service identified itself wins over the file
    ctx.state.model = {"dynamics": Identification(FIT, 0.9).as_dict()}
    assert identification(ctx).ku_um_per_v == 0.9


def test_noise_floor_is_the_mean_over_windows_of_the_max_deviation() -> None:
    y = np.tile([0.001, -0.001], 200) + 5.0               # ±1 nm about any mean
    y[:100] += np.linspace(0.0, 1e-3, 100)                # slow drift is removed per window (partly)
    assert noise_floor_nm(y[100:], 10_000, 0.002) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="window"):
        noise_floor_nm(y[:10], 10_000, 0.002)


class _Held:
    closed = 0

    def close(self) -> None:
        _Held.closed += 1


def test_bench_context_identifies_once_and_caches_k_u_per_rate_start_and_span(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import piezo_hil.bench as bench
    import piezo_hil.identification.dynamics as dyn
    from piezo_hil.trajectories import Sine

    calls: dict[str, list] = {"step": [], "ku": [], "held": []}
    monkeypatch.setattr(bench, "identify_step", lambda opts: calls["step"].append(1) or FIT)
    monkeypatch.setattr(bench, "initialised_bridge", lambda opts, r, s: calls["held"].append((r, s)) or _Held())
    monkeypatch.setattr(dyn, "loop_slope", lambda b, span, start: calls["ku"].append((span, start))
                        or SimpleNamespace(ku_um_per_v=1.0 + span / 10))
    ctx = bench.BenchContext(bench.BenchOptions(), _params())
    row = bench.Row("c", "ARC", bench.arc_thesis, Sine(2.4, 100.0), 10_000)
    rc = ctx.row(row)
    assert rc.span_um == pytest.approx(2.4)
    assert rc.ku == pytest.approx(1.24) and rc.ku == pytest.approx(1.24)
    assert ctx.row(row).ku == pytest.approx(1.24)
    assert calls["ku"] == [(pytest.approx(2.4), 0.0)]
    other = bench.Row("c", "ARC", bench.arc_thesis, Sine(9.0, 100.0), 10_000, start_v=-2.0)
    assert ctx.row(other).ku == pytest.approx(1.9)
    assert len(calls["ku"]) == 2 and calls["held"] == [(10_000, 0.0), (10_000, -2.0)]
    cfg = rc.identified(ARCConfig.thesis_ch3())
    assert cfg.theta0[:3] == pytest.approx(theta0_from(FIT, 1.24)[:3])
    assert rc.step_fit is FIT and ctx.step_fit() is FIT and calls["step"] == [1]
    assert isinstance(rc.dynamics(), StageDynamicsInverse)
    n = _Held.closed
    ctx.close()
    assert _Held.closed == n + 2
