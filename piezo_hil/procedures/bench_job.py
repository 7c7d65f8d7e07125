"""``piezo-hil bench``: the headline benchmark (piezo_hil.bench) as a job.

It runs on the emulated twin whatever ``bridge.url`` says: it needs the twin's true position
and an exact copy of the initialised state for every row. ``init.rate_v_per_s`` and
``init.hold_s`` set the initialisation (the thesis's 0.1 V/s and 10 s by default),
``trajectory.periods`` the periods per row; ``--rows`` keeps the rows whose name contains one
of the given words (separated by commas, or by semicolons when a word itself has a comma, as in
"time harmonics 1,3,5"); ``--out`` writes the markdown table (default: no file).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from piezo_hil.bench import BenchOptions, format_table, markdown, run_bench
from piezo_hil.jobs import JobContext


def row_words(text: str) -> tuple[str, ...]:
    """The words of ``--rows``: split on semicolons if there is one, else on commas; blanks dropped."""
    sep = ";" if ";" in text else ","
    return tuple(w.strip() for w in text.split(sep) if w.strip())


def bench_options(ctx: JobContext) -> BenchOptions:
    c = ctx.config
    return BenchOptions(init_rate_v_per_s=c.init.rate_v_per_s, hold_s=c.init.hold_s,
                        periods=float(c.trajectory.periods), rows=row_words(ctx.args.get("rows") or ""))


def bench_job(ctx: JobContext) -> dict[str, Any]:
    opts = bench_options(ctx)

    def progress(name: str, i: int, n: int) -> None:
        ctx.check_stop()
        if i == 0:
            ctx.progress.phase("benchmark", total=float(n))
        ctx.progress.update(float(i), name)

    run = run_bench(opts, progress=progress, should_stop=ctx.stop.is_set)
    ctx.check_stop()
    table = format_table(run)
    out: dict[str, Any] = {"rows": len(run.results), "failed": sum(1 for r in run.results if r.error),
                           "wall_s": run.wall_s, "table": table}
    dest = ctx.args.get("out")
    if dest:
        p = Path(dest)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(markdown(run), encoding="utf-8")
        out["markdown"] = str(p)
    for fs, v in run.noise_floor_nm.items():
        out[f"noise_floor_{fs // 1000}kHz_nm"] = v
    floors: dict[str, Any] = {}
    for rr in run.results:
        fl, tn = rr.extra.get("closed_floor"), rr.extra.get("tracking_noise")
        if fl is not None:
            floors[rr.name] = {"hold": fl.as_dict(), "tracking_noise": None if tn is None else tn.as_dict()}
    if floors:
        out["closed_loop_floors_nm"] = floors
    return out
