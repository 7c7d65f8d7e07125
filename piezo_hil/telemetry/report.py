"""Render a recorded run into thesis-style PNG figures and a short markdown summary.

``python -m piezo_hil.telemetry.report RUN.mcap --out DIR [--period-s T]``

Figures: ``trajectory.png`` (y_d and y), ``error.png`` (e in nm, whole run and the last two
periods), ``input.png`` (u), ``theta.png`` (parameter estimates), ``loop.png`` (the loop before
compensation, y against u, and after, y against y_d). Metrics (thesis §3.4.3): L2[e], e_M and
e_F over the last two periods of a periodic reference.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from piezo_hil.errors import DataError  # noqa: E402
from piezo_hil.metrics import TrackingMetrics, tracking_metrics  # noqa: E402
from piezo_hil.telemetry.replay import RunData, load_run  # noqa: E402

_STYLE = {
    "font.family": "serif",
    "font.size": 9,
    "axes.linewidth": 0.6,
    "axes.grid": True,
    "grid.linewidth": 0.3,
    "grid.alpha": 0.6,
    "lines.linewidth": 0.8,
    "legend.fontsize": 8,
    "legend.frameon": False,
    "savefig.dpi": 150,
    "savefig.bbox": "tight",
    "axes.formatter.useoffset": False,
}
_MAX_POINTS = 20_000  # plotted per line; longer series are drawn as a min/max envelope


def _run_metrics(t_s: np.ndarray, y_um: np.ndarray, yd_um: np.ndarray,
                 period_s: float | None) -> tuple[TrackingMetrics | None, float | None]:
    """§3.4.3's indices (``piezo_hil.metrics``) over the samples that have a reference, and the
    period e_F used; (None, None) without two such samples. Without a period, or in a run
    shorter than two, e_F is over the last 10 % of the run."""
    ok = np.isfinite(yd_um) & np.isfinite(y_um) & np.isfinite(t_s)
    if np.count_nonzero(ok) < 2:
        return None, None
    t, y, yd = t_s[ok], y_um[ok], yd_um[ok]
    if period_s is not None and 2.0 * period_s > float(t[-1] - t[0]):
        period_s = None
    return tracking_metrics(t, y, yd, period_s), period_s


def find_period_s(config: Mapping[str, Any] | None) -> float | None:
    """A reference period from a run's config: ``period_s``, or 1 / ``frequency_hz`` (also ``freq_hz``, ``f_hz``)."""
    if not config:
        return None
    stack: list[Any] = [config]
    while stack:
        d = stack.pop(0)
        if not isinstance(d, Mapping):
            continue
        for k, v in d.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
                if k == "period_s":
                    return float(v)
                if k in ("frequency_hz", "freq_hz", "f_hz"):
                    return 1.0 / float(v)
        stack.extend(v for v in d.values() if isinstance(v, Mapping))
    return None


def _envelope(t: np.ndarray, v: np.ndarray, n_max: int = _MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most ~n_max points that keep every bin's min and max (peaks stay visible)."""
    if t.size <= n_max:
        return t, v
    nb = n_max // 2
    edges = np.linspace(0, t.size, nb + 1).astype(int)
    lo = np.minimum.reduceat(v, edges[:-1])
    hi = np.maximum.reduceat(v, edges[:-1])
    tt = np.repeat(t[edges[:-1]], 2)
    vv = np.empty(2 * nb)
    vv[0::2], vv[1::2] = lo, hi
    return tt, vv


def _plot(ax: Any, t: np.ndarray, v: np.ndarray, **kw: Any) -> None:
    ok = np.isfinite(v)
    if ok.any():
        ax.plot(*_envelope(t[ok], v[ok]), **kw)


def render_report(
    run_or_path: RunData | str | Path, out_dir: str | Path, *, period_s: float | None = None
) -> tuple[Path, list[Path], TrackingMetrics | None]:
    """Write the figures and ``summary.md`` into ``out_dir``; returns (summary, figures, metrics)."""
    run = run_or_path if isinstance(run_or_path, RunData) else load_run(run_or_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if run.n == 0:
        raise DataError(f"{run.path}: the run holds no samples, nothing to report")
    period = period_s if period_s is not None else find_period_s(run.config)
    t = run.run_time_s  # phases that restart t_s at 0 are drawn one after the other
    u, y, yd = run.u_v, run.y_um, run.yd_um
    e = run.e_um
    has_ref = bool(np.isfinite(yd).any())
    figs: list[Path] = []
    with plt.rc_context(_STYLE):
        fig, ax = plt.subplots(figsize=(6, 2.6))
        if has_ref:
            _plot(ax, t, yd, color="tab:red", label="$y_d$ desired")
        _plot(ax, t, y, color="tab:blue", label="$y$ measured")
        if np.isfinite(run.y_true_um).any():
            _plot(ax, t, run.y_true_um, color="0.5", ls="--", label="$y$ true (twin)")
        ax.set(xlabel="time (s)", ylabel="displacement (µm)", title="(a) Trajectory")
        ax.legend(loc="best")
        figs.append(_save(fig, out / "trajectory.png"))

        if has_ref:
            n_panels = 2 if period else 1
            fig, axs = plt.subplots(n_panels, 1, figsize=(6, 2.4 * n_panels), squeeze=False)
            _plot(axs[0, 0], t, e * 1e3, color="k")
            axs[0, 0].set(xlabel="time (s)", ylabel="e (nm)", title="(b) Tracking error $e = y - y_d$")
            if period:
                last = t >= t[-1] - 2 * period
                _plot(axs[1, 0], t[last], e[last] * 1e3, color="k")
                axs[1, 0].set(xlabel="time (s)", ylabel="e (nm)", title="Final tracking error (last two periods)")
            fig.tight_layout()
            figs.append(_save(fig, out / "error.png"))

        fig, ax = plt.subplots(figsize=(6, 2.4))
        _plot(ax, t, u, color="tab:green")
        ax.set(xlabel="time (s)", ylabel="u (V)", title="(c) Control input")
        figs.append(_save(fig, out / "input.png"))

        theta = {k: v for k, v in run.theta.items() if np.isfinite(v).any()}
        if theta:
            fig, axs = plt.subplots(len(theta), 1, figsize=(6, 1.5 * len(theta) + 0.6), sharex=True, squeeze=False)
            for ax, (name, v) in zip(axs[:, 0], theta.items()):
                _plot(ax, t, v, color="tab:purple")
                ax.set_ylabel(name)
            axs[0, 0].set_title("(d) Parameter estimates $\\hat\\theta$")
            axs[-1, 0].set_xlabel("time (s)")
            fig.tight_layout()
            figs.append(_save(fig, out / "theta.png"))

        ncols = 2 if has_ref else 1
        fig, axs = plt.subplots(1, ncols, figsize=(3.2 * ncols, 3.0), squeeze=False)
        k = max(1, run.n // _MAX_POINTS)
        axs[0, 0].plot(u[::k], y[::k], color="tab:blue")
        axs[0, 0].set(xlabel="u (V)", ylabel="y (µm)", title="Before compensation: y against u")
        if has_ref:
            ok = np.isfinite(yd)
            axs[0, 1].plot(yd[ok][::k], y[ok][::k], color="tab:blue")
            lim = [float(np.nanmin(yd)), float(np.nanmax(yd))]
            axs[0, 1].plot(lim, lim, color="tab:red", lw=0.6, ls="--", label="ideal")
            axs[0, 1].set(xlabel="$y_d$ (µm)", ylabel="y (µm)", title="After compensation: y against $y_d$")
            axs[0, 1].legend(loc="best")
        fig.tight_layout()
        figs.append(_save(fig, out / "loop.png"))

    metrics, used_period = _run_metrics(t, y, yd, period) if has_ref else (None, None)
    summary = out / "summary.md"
    summary.write_text(_markdown(run, metrics, used_period, figs, out))
    return summary, figs, metrics


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path)
    plt.close(fig)
    return path


def _markdown(run: RunData, m: TrackingMetrics | None, period_s: float | None, figs: list[Path], out: Path) -> str:
    r = run.run
    s = run.summary
    lines = [f"# Run `{run.name}`", ""]
    rate = r.get("sample_rate_hz") or "?"
    rt = run.run_time_s
    dur = float(rt[-1] - rt[0]) if run.n else 0.0
    lines += [
        f"- run id: `{r.get('run_id', '?')}`; software: piezo-hil {r.get('software_version', '?')}",
        f"- bridge: {json.dumps(run.bridge_info) if run.bridge_info else 'not recorded'}",
        f"- samples: {run.n} over {dur:.6g} s (sample rate {rate} Hz); events: {len(run.events)}",
    ]
    if not run.finished:
        lines.append(f"- **recording not finished**: {run.problem}")
    if s is not None:
        lines.append(f"- lost samples: {s['lost']} (by sink: {s['lost_by_sink']})")
        if s["sink_errors"]:
            lines.append(f"- **sink errors**: {s['sink_errors']}")
    if run.losses:
        lines.append(f"- gaps in this file (first index, count): {run.losses}")
    lines += ["", "## Metrics", ""]
    if m is None:
        lines.append("No reference y_d in this run: no tracking metrics.")
    else:
        window = (f"the last two periods (T = {period_s:g} s)" if period_s is not None else
                  "the last 10 % of the run (no period of two or more known; give --period-s)")
        lines += [
            "| L2[e] (nm) | e_M (nm) | e_F (nm) | max error (% of range) | MSE (µm²) |",
            "|---|---|---|---|---|",
            f"| {m.L2_nm:.4g} | {m.e_M_nm:.4g} | {m.e_F_nm:.4g} | {m.max_error_pct:.3g} | {m.mse_um2:.3g} |",
            "",
            f"On the measured position, e = y - y_d (§3.4.3, `piezo_hil.metrics`); e_F over {window}; "
            f"the range is the span of y_d, {m.range_um:.4g} µm.",
        ]
    if run.model:
        lines += ["", "## Identified model", "", "```json", json.dumps(run.model, indent=1), "```"]
    if run.events:
        lines += ["", "## Events", "", "| t (s) | kind | message |", "|---|---|---|"]
        for ev in run.events[:30]:
            lines.append(f"| {ev.t_s:.6g} | {ev.kind} | {ev.message} |")
        if len(run.events) > 30:
            lines.append(f"| … | | {len(run.events) - 30} more |")
    lines += ["", "## Figures", ""]
    lines += [f"![{p.stem}]({p.relative_to(out)})" for p in figs]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m piezo_hil.telemetry.report", description="Render a run's report.")
    p.add_argument("mcap", help="a run recorded by the MCAP sink")
    p.add_argument("--out", required=True, help="directory for the figures and summary.md")
    p.add_argument("--period-s", type=float, default=None, help="reference period for e_F (else from the config)")
    a = p.parse_args(argv)
    summary, figs, m = render_report(a.mcap, a.out, period_s=a.period_s)
    print(f"wrote {summary} and {len(figs)} figures")
    if m is not None:
        print(f"L2[e] = {m.L2_nm:.4g} nm, e_M = {m.e_M_nm:.4g} nm, e_F = {m.e_F_nm:.4g} nm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
