"""`piezo-hil` on the fake bridge and jobs, for the signal tests: python cli_fake.py LOG ARG...

Bridge calls and recorder events are appended to LOG as JSON lines. With HIL_FAKE_SLOW=1 the
init job takes 100 000 steps of 1 ms, so that there is time to signal it.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import hil_fakes  # this script's own directory is on sys.path

from piezo_hil.cli import main

log = Path(sys.argv[1])
reg = hil_fakes.registry()
if os.environ.get("HIL_FAKE_SLOW") == "1":
    def slow_init(ctx: Any) -> Any:
        ctx.args.setdefault("steps", 100_000)
        ctx.args.setdefault("step_s", 0.001)
        return hil_fakes.init_job(ctx)

    reg.register("init", slow_init)
sys.exit(main(sys.argv[2:], registry=reg,
              bridge_factory=lambda url, cfg: hil_fakes.FakeBridge(url, log=log),
              recorder_factory=hil_fakes.RecorderFactory(log)))
