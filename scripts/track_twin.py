#!/usr/bin/env python3
"""Tracking results on the twin beside the thesis's figures: now the headline benchmark.

This script grew into ``piezo_hil.bench`` (``piezo-hil bench``, ``scripts/bench_tracking.py``):
every row of the thesis's result tables with every controller, from one initialisation per
rate and start input. It is kept as a name that points there.

    PYTHONPATH=. python scripts/track_twin.py [--init thesis|quick] [--rows WORD,...]
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_tracking import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
