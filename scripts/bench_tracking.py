#!/usr/bin/env python3
"""The headline tracking benchmark on the twin (the same code as `piezo-hil bench`).

    PYTHONPATH=. python scripts/bench_tracking.py                   # everything, thesis initialisation
    PYTHONPATH=. python scripts/bench_tracking.py --init quick --rows "Table 3.1"
    PYTHONPATH=. python scripts/bench_tracking.py --out docs/results.md

--init thesis: 0 → 10 → -2 V at 0.1 V/s, 10 s hold (one initialisation per rate and start input);
--init quick:  the same at 10 V/s with a 0.5 s hold.
Prints one table: the thesis's figures beside ours (measured and true position) and the
per-tick cost of each controller; with --out, writes it as markdown too.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from piezo_hil.bench import BenchOptions, floor_lines, floor_note, format_table, markdown, run_bench


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--init", choices=("thesis", "quick"), default="thesis")
    ap.add_argument("--rows", default="", help="comma-separated words: keep rows whose case or controller has one")
    ap.add_argument("--periods", type=float, default=20.0)
    ap.add_argument("--out", help="write the markdown table here")
    a = ap.parse_args(argv)
    opts = BenchOptions(init_rate_v_per_s=0.1 if a.init == "thesis" else 10.0,
                        hold_s=10.0 if a.init == "thesis" else 0.5, periods=a.periods,
                        rows=tuple(s.strip() for s in a.rows.split(",") if s.strip()))
    run = run_bench(opts, progress=lambda name, i, n: print(f"[{i}/{n - 1}] {name}", file=sys.stderr, flush=True))
    print(format_table(run))
    for line in floor_lines(run):
        if line:
            print(line)
    note = floor_note(run)
    if note:
        print(note)
    print(f"whole run: {run.wall_s:.0f} s wall")
    if a.out:
        Path(a.out).write_text(markdown(run), encoding="utf-8")
        print(f"written: {a.out}")
    return 1 if any(r.error for r in run.results) else 0


if __name__ == "__main__":
    raise SystemExit(main())
