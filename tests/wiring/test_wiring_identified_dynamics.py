"""`identify` with identify.dynamics = true saves the step fit and k_u; `track --controller arc_dahl`
then loads them: identified θ̂(0) and the model driven at g_d = H⁻¹ y_d (docs/cli.md)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from piezo_hil.cli import main

FAST = ["--set", "init.rate_v_per_s=20", "--set", "init.hold_s=0.2", "-q"]


def test_identified_dynamics_reach_the_tracking_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    old = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert main(["identify", *FAST, "--set", "identify.rate_v_per_s=5", "--set", "identify.dynamics=true"]) == 0
        out = capsys.readouterr().out
        doc = json.loads((tmp_path / ".piezo-hil" / "controller.json").read_text())
        ident = doc["identification"]
        assert ident["step"]["fast_fraction"] == pytest.approx(0.82, abs=0.03)     # the twin's 0.82 / 2.4 ms
        assert ident["step"]["tau2_s"] == pytest.approx(2.4e-3, rel=0.1)
        assert 0.9 < ident["ku_um_per_v"] < 1.6 and ident["span_um"] == pytest.approx(2.4)
        assert doc["arc"]["theta0"][0] == pytest.approx(1.0 / (ident["step"]["fast_fraction"] * ident["ku_um_per_v"]))
        assert "identify.ku_um_per_v" in out
        assert main(["track", *FAST, "--controller", "arc_dahl", "--periods", "6"]) == 0
        out = capsys.readouterr().out
    finally:
        os.chdir(old)
    assert "track.identified_dynamics = True" in out
    e_m = float(next(line.split("=")[1] for line in out.splitlines() if "track.measured_e_M_nm" in line))
    assert e_m < 40.0                                   # the thesis's θ̂(0) at y_d gives about 90 nm
