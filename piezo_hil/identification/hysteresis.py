"""Identification of the extended Dahl model from one outer loop (thesis §2.4).

The outer loop is a pseudo-static bottom → top → bottom sweep of the input u (V)
with the displacement y (µm) recorded. On it, with x = y - y0,

    ascending   u_a = u0 + x/k + h1·(1 - e^{-σx})                 + P(x)
    descending  u_d = u0 + x/k + h1·(z_r - 1 + e^{-σ(x_r - x)})   + P(x),   z_r = 1 - e^{-σ x_r}

P(x) = Σ_{i=2..N} h_i x^i. Two fits:

* `fit_derivative`: the thesis's least squares on the sum and difference of
  du/dy along the two branches (eq. 2.13, 2.14). Exact on clean data, but it
  differentiates measured data, so sensor noise is amplified.
* `fit_varpro`: variable projection on the branch solution itself. For a given
  (σ, y0, y_r) the model is linear in (u0, 1/k, h1, …, hN), which are
  eliminated by weighted linear least squares; scipy's least_squares searches
  the three nonlinear ones. No derivative of data is taken. The residual is
  weighted by 1/(du/dy) so it is measured in µm, where the noise is.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize

from piezo_hil.errors import ConfigError, DataError
from piezo_hil.models.dahl import DahlModel, DahlParams

Array = NDArray[np.float64]

MIN_SAMPLES = 40          # per loop
MIN_BRANCH_SAMPLES = 12   # per branch
Y_SPAN_UM = (0.05, 2000.0)   # a displacement span outside this is not in µm
U_SPAN_V = (0.01, 1000.0)    # an input span outside this is not in V


# --- the data ---------------------------------------------------------------
@dataclass(frozen=True)
class OuterLoop:
    """One validated outer loop: ascending on [0, i_top], descending on [i_top, end]."""

    t_s: Array
    u_v: Array
    y_um: Array
    i_top: int
    source: str = ""

    @property
    def ascending(self) -> slice:
        return slice(0, self.i_top + 1)

    @property
    def descending(self) -> slice:
        return slice(self.i_top, self.u_v.size)

    @property
    def range_um(self) -> float:
        return float(np.max(self.y_um) - np.min(self.y_um))


def _finite(name: str, a: Array) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        raise DataError(f"{name} has {int(bad.sum())} NaN/inf sample(s), the first at index "
                        f"{int(np.flatnonzero(bad)[0])}")


def _directions(u: Array) -> Array:
    """Sign of each non-zero step of u, holds removed."""
    du = np.diff(u)
    return np.sign(du[du != 0.0])


def outer_loop(t_s: ArrayLike, u_v: ArrayLike, y_um: ArrayLike, source: str = "") -> OuterLoop:
    """Validate a recorded loop and split it at its reversal. Bad data raises DataError naming what.

    A leading descent (the tail of an initialisation) and holds are allowed; the
    loop proper must be one rise of u followed by one fall.
    """
    cols = {"t_s": np.asarray(t_s, dtype=float), "u_v": np.asarray(u_v, dtype=float),
            "y_um": np.asarray(y_um, dtype=float)}
    for name, a in cols.items():
        if a.ndim != 1:
            raise DataError(f"{name} must be one-dimensional, got shape {a.shape}")
    lengths = {name: a.size for name, a in cols.items()}
    if len(set(lengths.values())) != 1:
        raise DataError(f"columns have different lengths: {lengths}")
    t, u, y = cols["t_s"], cols["u_v"], cols["y_um"]
    if t.size < MIN_SAMPLES:
        raise DataError(f"loop too short: {t.size} samples, need at least {MIN_SAMPLES}")
    for name, a in cols.items():
        _finite(name, a)
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0])
        raise DataError(f"time t_s is not strictly increasing at index {k + 1} "
                        f"({t[k]!r} then {t[k + 1]!r})")
    y_span = float(np.ptp(y))
    u_span = float(np.ptp(u))
    if not Y_SPAN_UM[0] <= y_span <= Y_SPAN_UM[1]:
        hint = "metres or mm?" if y_span < Y_SPAN_UM[0] else "nm?"
        raise DataError(f"y_um spans {y_span:.3g}, outside {Y_SPAN_UM[0]}..{Y_SPAN_UM[1]} µm: wrong units "
                        f"({hint}); give the displacement in µm")
    if not U_SPAN_V[0] <= u_span <= U_SPAN_V[1]:
        hint = "kV?" if u_span < U_SPAN_V[0] else "mV or DAC codes?"
        raise DataError(f"u_v spans {u_span:.3g}, outside {U_SPAN_V[0]}..{U_SPAN_V[1]} V: wrong units "
                        f"({hint}); give the input in V")
    # trim a leading descent: the loop starts at the lowest input before the top
    i_top = int(np.argmax(u))
    i_bot = int(np.argmin(u[: i_top + 1]))
    if i_top == i_bot or i_top == u.size - 1:
        raise DataError("no reversal in u_v: the input must rise to a top and fall back "
                        "(bottom → top → bottom)")
    sl = slice(i_bot, None)
    t, u, y = t[sl], u[sl], y[sl]
    i_top -= i_bot
    dirs = _directions(u)
    changes = int(np.count_nonzero(np.diff(dirs)))
    if changes != 1:
        raise DataError(f"u_v has {changes} reversals after its lowest point; an outer loop has exactly one "
                        "(bottom → top → bottom)")
    n_a, n_d = i_top + 1, u.size - i_top
    if min(n_a, n_d) < MIN_BRANCH_SAMPLES:
        raise DataError(f"loop too short: ascending branch has {n_a} samples, descending {n_d}; need "
                        f"{MIN_BRANCH_SAMPLES} each")
    if np.corrcoef(u[: i_top + 1], y[: i_top + 1])[0, 1] <= 0:
        raise DataError("y_um falls while u_v rises on the ascending branch: check the sign or the column order")
    return OuterLoop(t_s=t, u_v=u, y_um=y, i_top=i_top, source=source)


def load_loop_csv(path: str | Path, t_col: str = "t_s", u_col: str = "u_v", y_col: str = "y_um",
                  y_scale: float = 1.0, u_scale: float = 1.0) -> OuterLoop:
    """Read an outer loop from a CSV file with a header row; columns are named.

    y_scale and u_scale convert the file's units to µm and V (e.g. y_scale=1e6 for metres).
    """
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            missing = [c for c in (t_col, u_col, y_col) if c not in header]
            if missing:
                raise DataError(f"{p}: column(s) {missing} not in the header {header}")
            rows = list(reader)
    except FileNotFoundError:
        raise DataError(f"loop file {p} does not exist") from None
    out: dict[str, list[float]] = {t_col: [], u_col: [], y_col: []}
    for i, row in enumerate(rows, start=2):
        for c in out:
            try:
                out[c].append(float(row[c]))
            except (TypeError, ValueError):
                raise DataError(f"{p}: line {i}, column {c!r}: {row.get(c)!r} is not a number") from None
    return outer_loop(np.array(out[t_col]), np.array(out[u_col]) * u_scale, np.array(out[y_col]) * y_scale,
                      source=str(p))


def load_loop_mcap(path: str | Path, phases: Sequence[str] = ("loop start", "major loop")) -> OuterLoop:
    """Read an outer loop from an MCAP recording of this project (a run of `procedures.identify`).

    The samples between the first of the named phase events and the next other
    phase event are taken; without such events, the whole recording.
    """
    from piezo_hil.telemetry.replay import load_run   # the telemetry part reads its own files

    p = Path(path)
    if not p.exists():
        raise DataError(f"loop file {p} does not exist")
    run = load_run(p)
    for col in ("t_s", "u_v", "y_um"):
        if col not in run.columns:
            raise DataError(f"{p}: recording has no column {col!r}")
    t, u, y = run.columns["t_s"], run.columns["u_v"], run.columns["y_um"]
    marks = [(float(e.t_s), e.message) for e in run.events if e.kind == "phase"]
    inside = [i for i, (_, msg) in enumerate(marks) if msg in phases]
    if inside:
        t0 = marks[inside[0]][0]
        later = [tm for tm, msg in marks[inside[-1] + 1:] if msg not in phases]
        t1 = later[0] if later else math.inf
        sel = (t >= t0 - 1e-12) & (t < t1 - 1e-12)
        t, u, y = t[sel], u[sel], y[sel]
    note = "" if run.finished else f" (incomplete recording: {run.problem})"
    return outer_loop(t, u, y, source=f"{p}{note}")


def synthetic_loop(params: DahlParams, u_top_v: float, n: int = 4000, noise_um: float = 0.0,
                   seed: int = 0, rate_v_per_s: float = 0.1) -> OuterLoop:
    """The outer loop the model itself predicts for a u0 → u_top → u0 triangle, with y noise (µm rms)."""
    m = DahlModel(params)
    m.reset_initialised()
    yg = np.linspace(params.y0, params.y0 + 4.0 * abs(u_top_v - params.u0) * params.k + 1.0, 20001)
    # the top in y: solve u_a(y) = u_top on a dense grid (u is increasing along the branch)
    ua = params.input_v(yg, -np.expm1(-params.sigma * (yg - params.y0)))
    if ua[-1] < u_top_v:
        raise DataError(f"synthetic_loop: u_top {u_top_v} V is beyond the model's reach")
    y_top = float(np.interp(u_top_v, ua, yg))
    n_half = n // 2
    y_dense = np.concatenate([np.linspace(params.y0, y_top, 8 * n_half), np.linspace(y_top, params.y0, 8 * n_half)[1:]])
    u_dense = m.input_v(y_dense)
    i_top_dense = 8 * n_half - 1
    u_up = np.linspace(params.u0, u_top_v, n_half)
    u_dn = np.linspace(u_top_v, params.u0, n - n_half + 1)[1:]
    y_up = np.interp(u_up, u_dense[: i_top_dense + 1], y_dense[: i_top_dense + 1])
    y_dn = np.interp(u_dn[::-1], u_dense[i_top_dense:][::-1], y_dense[i_top_dense:][::-1])[::-1]
    u = np.concatenate([u_up, u_dn])
    y = np.concatenate([y_up, y_dn])
    y = y + np.random.default_rng(seed).normal(0.0, noise_um, y.size) if noise_um > 0 else y
    t = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(u)) / rate_v_per_s)])
    return OuterLoop(t_s=t, u_v=u, y_um=y, i_top=n_half - 1, source="synthetic")


def simulate_dahl_plant(params: DahlParams, u_v: ArrayLike, model: DahlModel | None = None) -> Array:
    """The displacement (µm) of a plant that *is* the Dahl model, driven by the input u (V).

    Solves u_k = u(y_k; memory) sample by sample (safeguarded Newton on the
    monotone branch function, `DahlModel.peek`), then commits y_k to the memory.
    For studies and tests: a plant whose identification and compensation can
    be exact. model carries the memory (default: as after full-loop initialisation).
    """
    m = model if model is not None else DahlModel(params)
    if model is None:
        m.reset_initialised()
    p = params
    inv_k, h1, y0, u0 = 1.0 / p.k, p.h[0], p.y0, p.u0
    hp = p.h[1:]

    def f_and_slope(y: float, target: float) -> tuple[float, float]:
        z, dz = m.peek(y)
        x = y - y0
        poly = 0.0
        dpoly = 0.0
        for i, hi in enumerate(hp, start=2):
            poly += hi * x ** i
            dpoly += i * hi * x ** (i - 1)
        return u0 + x * inv_k + h1 * z + poly - target, inv_k + h1 * dz + dpoly

    u = np.asarray(u_v, dtype=float).ravel()
    out = np.empty(u.size)
    y = m.y_um
    for k, target in enumerate(u.tolist()):
        f, g = f_and_slope(y, target)
        if f == 0.0:
            out[k] = y
            m.update(y)
            continue
        # bracket the root: u(y) is increasing, so step from y in the direction of -f
        step = -f * p.k
        lo, hi = (y, y + step) if step > 0 else (y + step, y)
        while f_and_slope(hi, target)[0] < 0:
            hi += 2 * abs(step) + 1e-9
        while f_and_slope(lo, target)[0] > 0:
            lo -= 2 * abs(step) + 1e-9
        yk = y + step
        for _ in range(60):
            fk, gk = f_and_slope(yk, target)
            if fk > 0:
                hi = yk
            else:
                lo = yk
            nxt = yk - fk / gk if gk > 0 else 0.5 * (lo + hi)
            if not lo < nxt < hi:
                nxt = 0.5 * (lo + hi)
            if abs(nxt - yk) < 1e-13 or hi - lo < 1e-13:
                yk = nxt
                break
            yk = nxt
        m.update(yk)
        out[k] = yk
        y = yk
    return out


# --- the report ------------------------------------------------------------------
def _segments(x_cmd: Array) -> list[tuple[int, int]]:
    """Index ranges [a, b] of monotone runs of the commanded input (holds belong to the run before)."""
    du = np.diff(x_cmd)
    sgn = np.sign(du)
    idx = np.flatnonzero(sgn != 0)
    if idx.size == 0:
        return [(0, x_cmd.size - 1)]
    s = sgn[idx]
    cuts = idx[np.flatnonzero(np.diff(s) != 0) + 1]
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [x_cmd.size - 1]])
    return [(int(a), int(b)) for a, b in zip(starts, ends) if b > a]


def hysteresis_width_um(x: ArrayLike, y_um: ArrayLike, x_cmd: ArrayLike | None = None, n_bins: int = 200) -> float:
    """Largest spread of y between branches at the same x (µm): the hysteresis of the thesis's figures.

    Branches are the monotone runs of x_cmd (the commanded input; default x).
    Each branch is reduced to the means of (x, y) in n_bins bins of x — so
    sensor noise does not masquerade as hysteresis — and interpolated on a
    common grid inside its own x-range only; the spread is taken over the
    branches that cover each grid point.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y_um, dtype=float)
    segs = _segments(np.asarray(x if x_cmd is None else x_cmd, dtype=float))
    x_lo, x_hi = float(np.min(x)), float(np.max(x))
    edges = np.linspace(x_lo, x_hi, n_bins + 1)
    grid = 0.5 * (edges[:-1] + edges[1:])
    lo = np.full(n_bins, np.inf)
    hi = np.full(n_bins, -np.inf)
    count = np.zeros(n_bins, dtype=int)
    for a, b in segs:
        xs, ys = x[a:b + 1], y[a:b + 1]
        k = np.clip(np.searchsorted(edges, xs, side="right") - 1, 0, n_bins - 1)
        cnt = np.bincount(k, minlength=n_bins)
        has = cnt > 0
        if has.sum() < 2:
            continue
        xm = np.bincount(k, weights=xs, minlength=n_bins)[has] / cnt[has]
        ym = np.bincount(k, weights=ys, minlength=n_bins)[has] / cnt[has]
        o = np.argsort(xm)
        xm, ym = xm[o], ym[o]
        inside = (grid >= xm[0]) & (grid <= xm[-1])
        yi = np.interp(grid[inside], xm, ym)
        lo[inside] = np.minimum(lo[inside], yi)
        hi[inside] = np.maximum(hi[inside], yi)
        count[inside] += 1
    both = count >= 2
    return float(np.max(hi[both] - lo[both])) if both.any() else 0.0


def linearity_residual_um(x: ArrayLike, y_um: ArrayLike, x_cmd: ArrayLike | None = None, n_bins: int = 200) -> float:
    """Max deviation (µm) of y from the least-squares line through (x, y), branch by branch.

    Each branch (monotone run of x_cmd, default x) is reduced to bin means of
    (x, y) first, as in `hysteresis_width_um`, so sensor noise stays out of it.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y_um, dtype=float)
    a, b = np.polyfit(x, y, 1)
    r = y - (a * x + b)
    edges = np.linspace(float(np.min(x)), float(np.max(x)), n_bins + 1)
    worst = 0.0
    for s, e in _segments(np.asarray(x if x_cmd is None else x_cmd, dtype=float)):
        k = np.clip(np.searchsorted(edges, x[s:e + 1], side="right") - 1, 0, n_bins - 1)
        cnt = np.bincount(k, minlength=n_bins)
        has = cnt > 0
        mean = np.bincount(k, weights=r[s:e + 1], minlength=n_bins)[has] / cnt[has]
        worst = max(worst, float(np.max(np.abs(mean))))
    return worst


def compensated_input_v(params: DahlParams, u_v: ArrayLike, y_um: ArrayLike,
                        model: DahlModel | None = None) -> Array:
    """u - u_h(y): the input with the model's predicted hysteretic part removed (§2.5).

    model carries the memory (default: a fresh model reset as after full-loop initialisation).
    """
    if model is None:
        model = DahlModel(params)
        model.reset_initialised()
    return np.asarray(u_v, dtype=float) - model.hysteretic_v(y_um)


@dataclass
class FitResult:
    """A fitted model with its quality on the loop it came from."""

    params: DahlParams
    method: str
    rms_residual_v: float           # rms of u - û over the loop
    rms_residual_um: float          # the same, converted through du/dy into µm
    range_um: float
    hysteresis_before_um: float     # spread of y at the same u (§2.5.1)
    hysteresis_after_um: float      # spread of y at the same u - u_h(y)
    linearity_after_um: float       # max deviation of y from a line in u - u_h(y)
    n_samples: int
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def hysteresis_before_pct(self) -> float:
        return 100.0 * self.hysteresis_before_um / self.range_um

    @property
    def hysteresis_after_pct(self) -> float:
        return 100.0 * self.hysteresis_after_um / self.range_um

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["params"] = self.params.to_dict()
        d["hysteresis_before_pct"] = self.hysteresis_before_pct
        d["hysteresis_after_pct"] = self.hysteresis_after_pct
        return d

    def summary(self) -> str:
        p = self.params
        hs = ", ".join(f"h{i + 1}={v:.4g}" for i, v in enumerate(p.h))
        return (f"{self.method}: k={p.k:.4g} µm/V, σ={p.sigma:.4g} 1/µm, {hs}; u0={p.u0:.4g} V, "
                f"y0={p.y0:.4g} µm | rms residual {self.rms_residual_v * 1e3:.3g} mV = "
                f"{self.rms_residual_um * 1e3:.3g} nm | hysteresis {self.hysteresis_before_um:.3f} µm "
                f"({self.hysteresis_before_pct:.2f} %) → {self.hysteresis_after_um:.3f} µm "
                f"({self.hysteresis_after_pct:.2f} %) of {self.range_um:.3g} µm; linearity "
                f"{self.linearity_after_um:.3f} µm")


def _branch_z(y: Array, i_top: int, sigma: float, y0: float, yr: float) -> Array:
    """z along the outer loop: ascending from (y0, 0), descending from (y_r, z_r)."""
    z = np.empty_like(y)
    # no clamping at the reversals: noisy samples just beyond them use the smooth continuation
    z[: i_top + 1] = -np.expm1(-sigma * (y[: i_top + 1] - y0))
    zr = -math.expm1(-sigma * (yr - y0))
    z[i_top + 1:] = zr - 1.0 + np.exp(-sigma * (yr - y[i_top + 1:]))
    return z


def _loop_u(params: DahlParams, loop: OuterLoop, yr: float) -> Array:
    return params.input_v(loop.y_um, _branch_z(loop.y_um, loop.i_top, params.sigma, params.y0, yr))


def _report(params: DahlParams, loop: OuterLoop, method: str, yr: float, extra: dict[str, Any]) -> FitResult:
    u_hat = _loop_u(params, loop, yr)
    r = loop.u_v - u_hat
    dudy = _dudy(params, loop, yr)
    # compensation along the loop's own branch structure (known from the commanded input), so
    # sensor noise does not open spurious minor loops in the model's memory
    v = loop.u_v - params.hysteretic_v(loop.y_um, _branch_z(loop.y_um, loop.i_top, params.sigma, params.y0, yr))
    return FitResult(
        params=params, method=method,
        rms_residual_v=float(np.sqrt(np.mean(r ** 2))),
        rms_residual_um=float(np.sqrt(np.mean((r / dudy) ** 2))),
        range_um=loop.range_um,
        hysteresis_before_um=hysteresis_width_um(loop.u_v, loop.y_um),
        hysteresis_after_um=hysteresis_width_um(v, loop.y_um, x_cmd=loop.u_v),
        linearity_after_um=linearity_residual_um(v, loop.y_um, x_cmd=loop.u_v),
        n_samples=int(loop.u_v.size), extra=extra)


def _dudy(params: DahlParams, loop: OuterLoop, yr: float) -> Array:
    """du/dy of the model along the loop's branches (V/µm), analytic."""
    y = loop.y_um
    x = y - params.y0
    dz = np.empty_like(y)
    s = params.sigma
    dz[: loop.i_top + 1] = s * np.exp(-s * x[: loop.i_top + 1])
    dz[loop.i_top + 1:] = s * np.exp(-s * (yr - y[loop.i_top + 1:]))
    dp = np.zeros_like(y)
    for i, hi in enumerate(params.h[1:], start=2):
        dp += i * hi * x ** (i - 1)
    return 1.0 / params.k + params.h[0] * dz + dp


# --- the thesis's derivative least squares (eq. 2.13, 2.14) ---------------------------
def fit_derivative(loop: OuterLoop, order: int = 4, n_grid: int = 500) -> FitResult:
    """Least squares on d(u_d ± u_a)/dy over a common y grid (eq. 2.13 then 2.14).

    Coordinates are shifted to the loop's first sample (§2.4). Each branch is
    averaged in y bins, interpolated to the grid and differentiated numerically.
    """
    if order < 1:
        raise DataError(f"order must be >= 1, got {order}")
    y0, u0 = float(loop.y_um[0]), float(loop.u_v[0])
    y = loop.y_um - y0
    u = loop.u_v - u0
    yr = float(y[loop.i_top])
    a, d = loop.ascending, loop.descending
    lo = max(float(np.min(y[a])), float(np.min(y[d])))
    hi = min(float(np.max(y[a])), float(np.max(y[d])))
    if not hi > lo:
        raise DataError("fit_derivative: the two branches share no range of y")
    def bin_means(ys: Array, us: Array) -> tuple[Array, Array]:
        edges = np.linspace(lo, hi, n_grid + 1)
        k = np.searchsorted(edges, ys, side="right") - 1
        ok = (k >= 0) & (k < n_grid)
        cnt = np.bincount(k[ok], minlength=n_grid)
        ym = np.bincount(k[ok], weights=ys[ok], minlength=n_grid)
        um = np.bincount(k[ok], weights=us[ok], minlength=n_grid)
        has = cnt > 0
        if has.sum() < max(order + 3, 8):
            raise DataError("fit_derivative: too few samples inside the common range of the branches")
        ym, um = ym[has] / cnt[has], um[has] / cnt[has]
        o = np.argsort(ym)
        return ym[o], um[o]

    (ya_m, ua_m), (yd_m, ud_m) = bin_means(y[a], u[a]), bin_means(y[d], u[d])
    # the grid stays inside both branches' bin means, so nothing is extrapolated flat
    grid = np.linspace(max(ya_m[0], yd_m[0]), min(ya_m[-1], yd_m[-1]), n_grid)
    ua, ud = np.interp(grid, ya_m, ua_m), np.interp(grid, yd_m, ud_m)
    dsum = np.gradient(ua + ud, grid)
    ddif = np.gradient(ud - ua, grid)
    # (2.13): d(u_d+u_a)/dy = σ(u_d - u_a) + Σ_i 2 i h_i y^{i-1} + c
    cols = [ud - ua] + [2.0 * i * grid ** (i - 1) for i in range(2, order + 1)] + [np.ones_like(grid)]
    sol = np.linalg.lstsq(np.column_stack(cols), dsum, rcond=None)[0]
    sigma = float(sol[0])
    hpoly = [float(v) for v in sol[1:order]]
    if not sigma > 0:
        raise DataError(f"fit_derivative: eq. 2.13 gave σ = {sigma:.3g} <= 0; the loop is too noisy or not "
                        "an outer loop (try fit_varpro)")
    p_grid = sum(hi_ * grid ** i for i, hi_ in enumerate(hpoly, start=2)) if hpoly else np.zeros_like(grid)
    zr = -math.expm1(-sigma * yr)
    # (2.14): d(u_d-u_a)/dy - σ(u_d + u_a - 2P) = -(2σ y)·(1/k) - (σ z_r)·h1
    rhs = ddif - sigma * (ud + ua - 2.0 * p_grid)
    inv_k, h1 = np.linalg.lstsq(np.column_stack([-2.0 * sigma * grid, -sigma * zr * np.ones_like(grid)]),
                                rhs, rcond=None)[0]
    if not inv_k > 0:
        raise DataError(f"fit_derivative: eq. 2.14 gave 1/k = {inv_k:.3g} <= 0 (try fit_varpro)")
    params = DahlParams(k=float(1.0 / inv_k), sigma=sigma, h=(float(h1), *hpoly), u0=u0, y0=y0)
    return _report(params, loop, "derivative (eq. 2.13-2.14)", y0 + yr, {"n_grid": n_grid})


# --- variable projection on the branch solution -------------------------------------
def _basis(y: Array, i_top: int, sigma: float, y0: float, yr: float, order: int, scale: float) -> Array:
    x = (y - y0) / scale
    cols = [np.ones_like(y), x, _branch_z(y, i_top, sigma, y0, yr)]
    cols += [x ** i for i in range(2, order + 1)]
    return np.column_stack(cols)


def _lsq(A: Array, b: Array) -> Array:
    """Linear least squares for a tall, thin A: equilibrated normal equations plus one refinement step.

    Much cheaper than an SVD on 20k x 6, and the refinement brings the accuracy back to
    about cond(A)·eps, which is what the variable projection needs.
    """
    s = np.sqrt(np.einsum("ij,ij->j", A, A))
    s[s == 0] = 1.0
    As = A / s
    G = As.T @ As
    try:
        c = np.linalg.cholesky(G)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=None)[0]

    def solve(rhs: Array) -> Array:
        return np.linalg.solve(c.T, np.linalg.solve(c, rhs))

    th = solve(As.T @ b)
    th = th + solve(As.T @ (b - As @ th))
    return th / s


def _unpack(theta: Array, sigma: float, y0: float, scale: float, order: int) -> DahlParams:
    u0, a1, h1 = float(theta[0]), float(theta[1]), float(theta[2])
    hpoly = tuple(float(theta[1 + i]) / scale ** i for i in range(2, order + 1))
    if not a1 > 0:
        raise DataError(f"fit_varpro: the fit gave a non-positive gain (1/k = {a1 / scale:.3g} V/µm)")
    return DahlParams(k=scale / a1, sigma=sigma, h=(h1, *hpoly), u0=u0, y0=y0)


def fit_varpro(loop: OuterLoop, order: int = 4, max_samples: int = 20_000, refine: bool = True) -> FitResult:
    """Variable projection: σ, y0, y_r nonlinear; u0, 1/k, h1..hN eliminated by linear least squares.

    Noise-robust: no derivative of data is taken. Two stages:
    1. variable projection of the input error u - û(y), weighted by 1/(du/dy)
       (so it is in µm), from a coarse scan of σ;
    2. (refine=True) output-error least squares y - ŷ(u) over all parameters,
       ŷ the branch solution inverted by Newton's method. The sensor noise is in
       y, not in the commanded u, so this stage is free of the errors-in-variables
       bias of stage 1, which grows with the noise variance.
    Loops longer than max_samples are decimated by block averaging within each branch.
    """
    if order < 1:
        raise DataError(f"order must be >= 1, got {order}")
    y, u, i_top = _decimate(loop, max_samples)
    scale = max(float(np.ptp(y)), 1e-9)
    n_edge = max(3, min(20, i_top // 20))
    y0_guess = float(np.mean(y[:n_edge]))
    yr_guess = float(np.mean(y[i_top - n_edge // 2: i_top + n_edge // 2 + 1]))
    sub = OuterLoop(t_s=np.arange(y.size, dtype=float), u_v=u, y_um=y, i_top=i_top)

    def project(q: Array, w: Array) -> tuple[Array, Array]:
        sigma = math.exp(q[0]) / scale
        A = _basis(y, i_top, sigma, q[1], q[2], order, scale)
        theta = _lsq(A * w[:, None], u * w)
        return theta, (u - A @ theta) * w

    # a coarse scan of σ·span before the local search (the cost is not convex in σ)
    w = np.ones_like(y)
    scan = np.log(np.geomspace(0.05, 60.0, 40))
    costs = [float(np.sum(project(np.array([s_, y0_guess, yr_guess]), w)[1] ** 2)) for s_ in scan]
    q = np.array([scan[int(np.argmin(costs))], y0_guess, yr_guess])
    nfev = 0
    for _ in range(2):
        sol = optimize.least_squares(lambda q_: project(q_, w)[1], q, method="trf",
                                     bounds=([scan[0], -np.inf, -np.inf], [scan[-1], np.inf, np.inf]),
                                     x_scale=[1.0, 0.01 * scale, 0.01 * scale])
        q = sol.x
        nfev += int(sol.nfev)
        theta, _ = project(q, w)
        params = _unpack(theta, math.exp(q[0]) / scale, float(q[1]), scale, order)
        dudy = _dudy(params, sub, float(q[2]))
        if np.any(dudy <= 0):
            break
        w = 1.0 / dudy                              # residual in µm: Δy ≈ Δu / (du/dy)
    yr = float(q[2])
    stage = "varpro"
    if refine:
        p_all = np.concatenate([q, theta])

        def output_error(pv: Array) -> Array:
            try:
                prm = _unpack(pv[3:], math.exp(pv[0]) / scale, float(pv[1]), scale, order)
            except (DataError, ConfigError):
                return np.full(y.size, 1e3)
            return y - _invert_loop(prm, u, i_top, float(pv[2]), y)

        sol = optimize.least_squares(output_error, p_all, method="trf", x_scale="jac")
        nfev += int(sol.nfev)
        cand = _unpack(sol.x[3:], math.exp(sol.x[0]) / scale, float(sol.x[1]), scale, order)
        if sol.success and np.sum(sol.fun ** 2) <= np.sum(output_error(p_all) ** 2):
            params, yr, stage = cand, float(sol.x[2]), "varpro + output error"
    return _report(params, loop, stage, yr, {"y_top_um": yr, "nfev": nfev, "samples_used": int(y.size)})


def _invert_loop(params: DahlParams, u: Array, i_top: int, yr: float, y_start: Array) -> Array:
    """ŷ(u) on the outer loop's branches by Newton's method from y_start (µm)."""
    yy = np.array(y_start, dtype=float)
    sub = OuterLoop(t_s=np.arange(u.size, dtype=float), u_v=u, y_um=yy, i_top=i_top)
    for _ in range(30):
        z = _branch_z(yy, i_top, params.sigma, params.y0, yr)
        f = params.input_v(yy, z) - u
        g = _dudy(params, sub, yr)
        g = np.where(g > 1e-9, g, 1e-9)
        dy = f / g
        yy -= dy
        if float(np.max(np.abs(dy))) < 1e-10:
            break
    return yy


def _decimate(loop: OuterLoop, max_samples: int) -> tuple[Array, Array, int]:
    n = loop.u_v.size
    if n <= max_samples:
        return loop.y_um, loop.u_v, loop.i_top
    f = int(math.ceil(n / max_samples))
    parts_y: list[Array] = []
    parts_u: list[Array] = []

    def blocks(a: Array) -> Array:
        m = (a.size // f) * f
        head = a[:m].reshape(-1, f).mean(axis=1)
        return np.concatenate([head, [a[m:].mean()]]) if m < a.size else head

    for sl in (slice(0, loop.i_top + 1), slice(loop.i_top + 1, n)):
        parts_y.append(blocks(loop.y_um[sl]))
        parts_u.append(blocks(loop.u_v[sl]))
    i_top = parts_y[0].size - 1
    return np.concatenate(parts_y), np.concatenate(parts_u), i_top


def fit_outer_loop(loop: OuterLoop, method: str = "varpro", order: int = 4) -> FitResult:
    """Fit by name: "varpro" (default, noise-robust) or "derivative" (the thesis's eq. 2.13-2.14)."""
    if method == "varpro":
        return fit_varpro(loop, order=order)
    if method == "derivative":
        return fit_derivative(loop, order=order)
    raise DataError(f"unknown fit method {method!r}; choose 'varpro' or 'derivative'")


def parameter_errors(fit: DahlParams, true: DahlParams) -> dict[str, float]:
    """Relative errors of k, σ, h_i (fractions), for studies and tests."""
    out = {"k": fit.k / true.k - 1.0, "sigma": fit.sigma / true.sigma - 1.0}
    for i, (a, b) in enumerate(zip(fit.h, true.h), start=1):
        out[f"h{i}"] = a / b - 1.0 if b != 0 else a
    return out


def shaping_error_pct(fit: DahlParams, true: DahlParams, y_um: Sequence[float]) -> float:
    """Max difference of the shaping polynomials over y, in % of the true one's range there."""
    y = np.asarray(y_um, dtype=float)
    a, b = fit.shaping(y), true.shaping(y)
    return float(100.0 * np.max(np.abs(a - b)) / max(np.ptp(b), 1e-12))
