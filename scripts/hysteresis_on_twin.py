"""Thesis chapter 2 on the twin, at the thesis's rates: identify, validate, feed forward.

    PYTHONPATH=. python scripts/hysteresis_on_twin.py [--url twin://?seed=1] [--out out/hysteresis]
                                                     [--method varpro|derivative] [--quick]

Prints the identified model and its fit quality, the residual hysteresis of each
§2.5 experiment before and after compensation (µm and % of range), and the
§2.6 open-loop feedforward errors beside the thesis's figures. Saves the
model file and every figure under --out. --quick runs at 1 V/s instead of 0.1 V/s.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from piezo_hil.hal import open_bridge
from piezo_hil.procedures.feedforward import FeedforwardConfig, feedforward
from piezo_hil.procedures.identify import IdentifyConfig, identify
from piezo_hil.procedures.initialise import InitConfig
from piezo_hil.procedures.validation import ValidationConfig, validate

THESIS_VALIDATION_UM = {"first-order-ascending": 0.13, "first-order-descending": 0.13,
                        "decreasing-amplitude": 0.12}
THESIS_FF_MAX_UM = {0.2: 0.11, 2.0: 0.235}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="twin://?seed=1")
    ap.add_argument("--out", default="out/hysteresis")
    ap.add_argument("--method", default="varpro", choices=("varpro", "derivative"))
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    rate = 1.0 if a.quick else 0.1
    init = InitConfig(rate_v_per_s=rate)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    bridge = open_bridge(a.url)
    t0 = time.perf_counter()
    idr = identify(bridge, IdentifyConfig(rate_v_per_s=rate, init=init, method=a.method),
                   save_to=out / "model.dahl.json")
    print(f"identification from the major loop -2 → 7 → -2 V at {rate:g} V/s ({a.url}):")
    print("  " + idr.fit.summary())
    print(f"  model saved to {idr.model_path}")
    val = validate(bridge, idr.fit.params, ValidationConfig(rate_v_per_s=rate, init=init), out_dir=out)
    print("validation (§2.5), residual hysteresis = spread of y at the same input:")
    for v in val.values():
        ref = THESIS_VALIDATION_UM.get(v.name)
        print("  " + v.summary() + (f"   [thesis: {ref} µm]" if ref else ""))
    ff = feedforward(bridge, idr.fit.params, FeedforwardConfig(init=init), out_dir=out)
    print("open-loop feedforward (§2.6), 10 µm triangle, u = y_d/k + u_h(y_d):")
    for f in ff:
        ref = THESIS_FF_MAX_UM.get(f.speed_um_s) if f.initialised else None
        print("  " + f.summary() + (f"   [thesis max |e|: {ref} µm; 1.5x = {1.5 * ref:.3f}]" if ref else ""))
    print(f"figures in {out}/; wall time {time.perf_counter() - t0:.0f} s (twin in virtual time)")


if __name__ == "__main__":
    main()
