#!/usr/bin/env python3
"""Record one ARC tracking run on the twin to an .rrd file (the live Rerun view, saved).

    PYTHONPATH=. python scripts/record_track_rrd.py OUT.rrd [--case table31|10um] [--periods N]

The run is a real closed-loop tracking run through the Bridge (twin://, seed 1): a quick
full-loop initialisation (10 V/s, 0.5 s hold), then ``track`` with the thesis's ARC, every
sample handed to the telemetry publisher with the Rerun sink (the same sink and blueprint a
live run uses). The initialisation is played but its samples are not sent to the viewer: they
share the run-time axis with the tracking samples (both start at t = 0) and would hide them;
its phase event is kept in the event log.

Cases: ``table31`` — 2.4 µm 100 Hz sine at 50 kHz (Table 3.1);
       ``10um``    — 10 µm 100 Hz sine at 50 kHz from the bottom of the loop (§3.5.1's
                     trajectory, ARC alone), which opens the hysteresis loop wider.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from piezo_hil.control.arc import ARC, ARCConfig  # noqa: E402
from piezo_hil.hal import open_bridge  # noqa: E402
from piezo_hil.procedures.initialise import InitConfig  # noqa: E402
from piezo_hil.procedures.track import StartConfig, track  # noqa: E402
from piezo_hil.telemetry.publisher import Publisher  # noqa: E402
from piezo_hil.telemetry.rerun_sink import RerunSink  # noqa: E402
from piezo_hil.trajectories import Sine  # noqa: E402


class _NoOpenLoopBlocks:
    """A recorder that drops open-loop blocks (the initialisation's samples) and passes the
    closed-loop samples and every event on."""

    def __init__(self, rec: Any) -> None:
        self._rec = rec
        self.sample = rec.sample
        self.event = rec.event

    def block(self, *a: Any, **k: Any) -> None: ...


def make_case(case: str) -> tuple[ARC, Sine, float, float]:
    """Controller, trajectory, start input (V) and anchor offset (µm), as in scripts/track_twin.py."""
    if case == "table31":
        return ARC(ARCConfig.thesis_ch3()), Sine(2.4, 100.0), 0.0, 0.0
    s = (2.4 / 10.0) ** 2          # Γ scaled for the larger regressor
    cfg = ARCConfig.thesis_ch3()
    g = cfg.gamma
    return ARC(cfg.with_(gamma=(g[0] * s, g[1] * s, g[2] * s, g[3]))), Sine(10.0, 100.0), -2.0, 1.5


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--case", choices=("table31", "10um"), default="table31")
    ap.add_argument("--periods", type=float, default=20.0)
    ap.add_argument("--rate-hz", type=int, default=50_000)
    ap.add_argument("--loop-rate-hz", type=float, default=10_000.0,
                    help="points per second sent to the hysteresis-loop view (the sink's loop_rate_hz; "
                         "its default 1 kHz draws a short run's loop as a few dots)")
    a = ap.parse_args()
    ctrl, traj, start_v, offset = make_case(a.case)
    init = InitConfig(rate_v_per_s=10.0, hold_s=0.5)
    start = StartConfig(start_v=start_v, hold_s=0.5, rate_v_per_s=10.0)
    t0 = time.perf_counter()
    b = open_bridge("twin://?seed=1")
    pub = Publisher([functools.partial(RerunSink, save=a.out, loop_rate_hz=a.loop_rate_hz)])
    rec = pub.begin_run(
        "track", config={"case": a.case, "trajectory": traj.name, "rate_hz": a.rate_hz, "periods": a.periods,
                         "controller": type(ctrl).__name__, "init": "quick (10 V/s, 0.5 s hold)"},
        bridge_info=b.info.as_dict(), term_names=ctrl.term_names, theta_names=ctrl.theta_names,
        sample_rate_hz=a.rate_hz)
    try:
        res = track(b, ctrl, traj, rate_hz=a.rate_hz, periods=a.periods, initialise=init, start=start,
                    anchor_offset_um=offset, rec=_NoOpenLoopBlocks(rec))
    finally:
        summary = rec.close()
        b.close()
    m = res.metrics["measured"]
    print(f"{a.out}: {summary.samples} samples, lost {summary.lost}; e_M {m.e_M_nm:.1f} nm, "
          f"L2 {m.L2_nm:.2f} nm, e_F {m.e_F_nm:.2f} nm ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
