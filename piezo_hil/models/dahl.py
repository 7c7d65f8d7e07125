"""The extended Dahl hysteresis model of thesis chapter 2 (eq. 2.6–2.8).

The model runs *from the output to the input*: the displacement y (µm) drives a
normalised friction state z, and the input that produces y is

    u = u0 + (y - y0)/k + h1·z + Σ_{i=2..N} h_i·(y - y0)^i          (2.7, 2.8)

with (u0, y0) the loop origin: the bottom of the major loop, where the
identification starts (§2.4 shifts the coordinates so that this point is (0, 0)).

z obeys (1/σ)·dz/ds + z = z_i + sgn(v) (2.6), s the distance travelled in y.
On every branch it has the closed form of §2.7,

    z(y) = z_i + d·(1 - exp(-σ·d·(y - y_i)))                          (analytic branch)

from the reversal point (y_i, z_i) that opened the branch, d = ±1 its direction.
Both implementations below (`DahlModel.update`, per sample, and
`DahlModel.evaluate`, along a whole trajectory) use only this closed form, so
their accuracy does not depend on the step size in y.

Non-local memory (§2.3.3): the reversal points form a stack. When y crosses the
reversal point y_{i-1} of the parent loop, the two points of the closed minor
loop are popped and z continues on the parent branch as if the loop never
happened. The stack starts with a fictitious outer loop, z = 1 at y = +∞ and
z = 0 at y = -∞, that can never be wiped out, so 0 ≤ z ≤ 1 always.

Full-loop initialisation is idealised as "came down from y = +∞": the stack is
the fictitious loop plus a reversal at +∞, and the state descends with z = 0;
the first ascent from y0 then follows z = 1 - exp(-σ·(y - y0)), the ascending
outer loop of §2.4.
"""

from __future__ import annotations

import enum
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from piezo_hil.errors import ConfigError, DataError

MODEL_FORMAT = "piezo-hil.dahl-model"
MODEL_VERSION = 1

_INF = math.inf


@dataclass(frozen=True)
class DahlParams:
    """Parameters of the extended Dahl model.

    k      linear gain from u to y, µm/V
    sigma  decay rate of the Dahl state in displacement, 1/µm
    h      (h1, h2, …, hN): h1 in V (magnitude of the symmetric friction),
           h_i in V/µm^i (coefficients of the shaping polynomial); N = len(h) ≥ 1
    u0     input at the loop origin, V
    y0     displacement at the loop origin, µm
    """

    k: float
    sigma: float
    h: tuple[float, ...]
    u0: float = 0.0
    y0: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "h", tuple(float(v) for v in self.h))
        for name in ("k", "sigma", "u0", "y0"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"DahlParams.{name} must be a finite number, got {v!r}")
        if self.k <= 0.0:
            raise ConfigError(f"DahlParams.k (µm/V) must be > 0, got {self.k!r}")
        if self.sigma <= 0.0:
            raise ConfigError(f"DahlParams.sigma (1/µm) must be > 0, got {self.sigma!r}")
        if len(self.h) < 1:
            raise ConfigError("DahlParams.h must hold at least h1")
        if not all(math.isfinite(v) for v in self.h):
            raise ConfigError(f"DahlParams.h must be finite, got {self.h!r}")

    @property
    def order(self) -> int:
        """N, the order of the shaping polynomial (h1 counts as order 1)."""
        return len(self.h)

    def shaping(self, y_um: ArrayLike) -> NDArray[np.float64]:
        """Σ_{i=2..N} h_i·(y - y0)^i in V (the non-hysteretic nonlinear part, 2.7)."""
        x = np.asarray(y_um, dtype=float) - self.y0
        acc = np.zeros_like(x)
        for hi in reversed(self.h[1:]):  # Horner on x·(h2 + x·(h3 + …))
            acc = (acc + hi) * x
        return acc * x

    def input_v(self, y_um: ArrayLike, z: ArrayLike) -> NDArray[np.float64]:
        """u = u0 + (y - y0)/k + h1·z + Σ h_i (y - y0)^i (2.8), in V."""
        y = np.asarray(y_um, dtype=float)
        return self.u0 + (y - self.y0) / self.k + self.h[0] * np.asarray(z, dtype=float) + self.shaping(y)

    def hysteretic_v(self, y_um: ArrayLike, z: ArrayLike) -> NDArray[np.float64]:
        """u_h = h1·z + Σ h_i (y - y0)^i (2.7), the part compensation subtracts, in V."""
        return self.h[0] * np.asarray(z, dtype=float) + self.shaping(y_um)

    def to_dict(self) -> dict[str, Any]:
        return {"k_um_per_v": self.k, "sigma_per_um": self.sigma, "h": list(self.h),
                "u0_v": self.u0, "y0_um": self.y0}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DahlParams:
        keys = {"k_um_per_v", "sigma_per_um", "h", "u0_v", "y0_um"}
        missing = keys - set(d)
        if missing:
            raise ConfigError(f"Dahl parameters lack key(s) {sorted(missing)}")
        extra = set(d) - keys
        if extra:
            raise ConfigError(f"Dahl parameters have unknown key(s) {sorted(extra)}; allowed: {sorted(keys)}")
        h = d["h"]
        if not isinstance(h, list) or not all(isinstance(v, (int, float)) for v in h):
            raise ConfigError(f"Dahl parameter 'h' must be a list of numbers, got {h!r}")
        for key in keys - {"h"}:
            if not isinstance(d[key], (int, float)) or isinstance(d[key], bool):
                raise ConfigError(f"Dahl parameter {key!r} must be a number, got {d[key]!r}")
        return cls(k=float(d["k_um_per_v"]), sigma=float(d["sigma_per_um"]), h=tuple(float(v) for v in h),
                   u0=float(d["u0_v"]), y0=float(d["y0_um"]))


#: The thesis's stage, identified from its outer loop (§2.4), origin at (0, 0).
THESIS_PARAMS = DahlParams(k=1.961, sigma=0.356, h=(1.292, 3.12e-3, 1.36e-4, 9.04e-6))


class HysteresisState(enum.Enum):
    """What the model knows of the stage's loading history."""

    KNOWN = "known"      # reset to match a full-loop initialisation
    UNKNOWN = "unknown"  # no history: predictions carry an offset until the extremes are visited (§2.5.4)


class UnknownStateWarning(UserWarning):
    """The model is used while the stage's hysteresis state is unknown (no full-loop initialisation)."""


class DahlModel:
    """One extended Dahl model with its memory stack.

    `update(y)` advances by one sample (amortised O(1): each reversal is pushed
    once and popped at most once; the stack is preallocated, nothing grows per
    sample). `evaluate(y_array)` advances along a whole trajectory, vectorised
    over samples, and leaves the model in the same state as the same samples fed
    to `update`. The two can be interleaved.

    If the stack fills (capacity reversal points, default 1024), the innermost
    closed-loop pair below the current branch is merged away and `dropped`
    counts it; the current branch is unchanged, so z stays continuous.
    """

    def __init__(self, params: DahlParams, capacity: int = 1024) -> None:
        if capacity < 8:
            raise ConfigError(f"DahlModel capacity must be >= 8 reversal points, got {capacity}")
        self.params = params
        self._y0, self._u0, self._inv_k, self._h1 = params.y0, params.u0, 1.0 / params.k, params.h[0]
        self._hrev = tuple(reversed(params.h[1:]))
        self.capacity = int(capacity)
        self._ys: list[float] = [0.0] * self.capacity
        self._zs: list[float] = [0.0] * self.capacity
        self._n = 0
        self._d = 1.0
        self._y = 0.0
        self._z = 0.0
        self.dropped = 0
        self.state = HysteresisState.UNKNOWN
        self._warned = False
        self.scalar_below = 8   # evaluate: if segments average fewer samples than this, loop per sample
        self.reset_unknown(params.y0)

    # --- resets -----------------------------------------------------------
    def _fictitious(self) -> None:
        self._ys[0], self._zs[0] = _INF, 1.0    # z(-2) = 1 at y(-2) = +∞
        self._ys[1], self._zs[1] = -_INF, 0.0   # z(-1) = 0 at y(-1) = -∞
        self._n = 2
        self.dropped = 0

    def reset_initialised(self, y_um: float | None = None) -> None:
        """Memory as after a full-loop initialisation: descended from +∞ to y (default y0), z = 0."""
        self._fictitious()
        self._ys[2], self._zs[2] = _INF, 1.0    # the initialisation's top, beyond the range
        self._n = 3
        self._d = -1.0
        self._y = self.params.y0 if y_um is None else float(y_um)
        self._z = 0.0
        self.state = HysteresisState.KNOWN
        self._warned = False

    def reset_unknown(self, y_um: float, z: float = 0.5) -> None:
        """No known history: at y with state z (default the middle of the outer envelope).

        z is placed on a descending branch from a reversal on the fictitious
        ascending branch, so the memory stays a valid reversal sequence.
        """
        if not 0.0 < z <= 1.0:
            raise ConfigError(f"reset_unknown: z must lie in (0, 1], got {z!r}")
        self._fictitious()
        y = float(y_um)
        self._ys[2], self._zs[2] = y - math.log(z) / self.params.sigma, 1.0
        self._n = 3
        self._d = -1.0
        self._y = y
        self._z = z
        self.state = HysteresisState.UNKNOWN
        self._warned = False

    # --- inspection ---------------------------------------------------------
    @property
    def z(self) -> float:
        return self._z

    @property
    def y_um(self) -> float:
        return self._y

    @property
    def direction(self) -> int:
        return int(self._d)

    @property
    def depth(self) -> int:
        """Number of real reversal points held (the fictitious loop and the init top excluded)."""
        return max(0, self._n - 3)

    def reversals(self) -> list[tuple[float, float]]:
        """The memory stack as (y µm, z) pairs, outermost first (fictitious entries included)."""
        return [(self._ys[i], self._zs[i]) for i in range(self._n)]

    def _check_known(self) -> None:
        if self.state is HysteresisState.UNKNOWN and not self._warned:
            self._warned = True
            warnings.warn("Dahl model used with an unknown hysteresis state: run full-loop initialisation "
                          "first; until the trajectory visits both extremes its prediction has an offset "
                          "bounded by the loop width (thesis §2.5.4)", UnknownStateWarning, stacklevel=3)

    # --- per sample -----------------------------------------------------------
    def _push(self, y: float, z: float) -> None:
        n = self._n
        if n >= self.capacity and n - 3 >= 3:
            # merge away the innermost pair below the top; the top (current branch) is kept
            self._ys[n - 3], self._zs[n - 3] = self._ys[n - 1], self._zs[n - 1]
            n -= 2
            self.dropped += 1
        self._ys[n] = y
        self._zs[n] = z
        self._n = n + 1

    def update(self, y_um: float) -> float:
        """Advance to displacement y (µm) and return z. Amortised O(1)."""
        y = float(y_um)
        if y != y or y in (_INF, -_INF):
            raise DataError(f"DahlModel.update: displacement must be finite, got {y_um!r}")
        d = self._d
        if (y - self._y) * d < 0.0:              # reversal at the previous sample
            self._push(self._y, self._z)
            d = -d
            self._d = d
        ys = self._ys
        n = self._n
        while n > 3 and (y - ys[n - 2]) * d >= 0.0:   # crossed the parent reversal: wipe the loop out
            n -= 2
        self._n = n
        z = self._zs[n - 1] + d * -math.expm1(-self.params.sigma * d * (y - ys[n - 1]))
        self._y = y
        self._z = z
        return z

    def peek(self, y_um: float) -> tuple[float, float]:
        """(z, dz/dy) that `update(y)` would give, without changing the memory.

        (A full stack would merge its innermost pair on that update; peek ignores
        that, which changes nothing on the current branch.)
        """
        y = float(y_um)
        d = self._d
        n = self._n
        ys, zs = self._ys, self._zs
        t = n - 1
        pushed = (y - self._y) * d < 0.0
        if pushed:                                   # a reversal at the previous sample, virtually
            d = -d
            t = n

        def at(i: int) -> tuple[float, float]:
            return (self._y, self._z) if (pushed and i == n) else (ys[i], zs[i])

        while t > 2 and (y - at(t - 1)[0]) * d >= 0.0:
            t -= 2
        yr, zr = at(t)
        e = math.exp(-self.params.sigma * d * (y - yr))
        return zr + d * (1.0 - e), self.params.sigma * e

    def step(self, y_um: float) -> float:
        """Advance to y and return the input u (V) that produces it (eq. 2.8)."""
        if not self._warned and self.state is HysteresisState.UNKNOWN:
            self._check_known()
        z = self.update(y_um)
        x = y_um - self._y0
        poly = 0.0
        for hi in self._hrev:                 # Horner on x·(h2 + x·(h3 + …)), preallocated coefficients
            poly = (poly + hi) * x
        return self._u0 + x * self._inv_k + self._h1 * z + poly * x

    def feedforward_v(self, y_d_um: float) -> float:
        """Inverse-free feedforward: u_ff = y_d/k + u_h(y_d), the model driven by the desired y (§2.6)."""
        return self.step(y_d_um)

    # --- along a trajectory -----------------------------------------------------
    def evaluate(self, y_um: ArrayLike) -> NDArray[np.float64]:
        """Advance along the samples y (µm); return z at each. Same result as `update` per sample."""
        y = np.asarray(y_um, dtype=float).ravel()
        m = y.size
        if m == 0:
            return np.empty(0)
        if not np.all(np.isfinite(y)):
            bad = int(np.flatnonzero(~np.isfinite(y))[0])
            raise DataError(f"DahlModel.evaluate: displacement sample {bad} is {y[bad]!r}, not finite")
        prev = np.empty(m)
        prev[0] = self._y
        prev[1:] = y[:-1]
        s = np.sign(y - prev)
        nz = s != 0.0
        # direction after each sample: the last non-zero step (zero steps keep the direction)
        last = np.where(nz, np.arange(m), -1)
        np.maximum.accumulate(last, out=last)
        sd = np.where(last >= 0, s[np.maximum(last, 0)], self._d)
        before = np.empty(m)
        before[0] = self._d
        before[1:] = sd[:-1]
        rev = np.flatnonzero(sd != before)          # reversal between sample r-1 and r
        if rev.size * self.scalar_below > m:        # reversals at most samples (noise): the scalar
            out = np.empty(m)                       # loop is cheaper than one numpy call per segment
            upd = self.update
            for i, v in enumerate(y.tolist()):
                out[i] = upd(v)
            return out
        bounds = np.concatenate(([0], rev, [m])).tolist()
        yl = y.tolist()
        yref = np.empty(m)
        zref = np.empty(m)
        dref = np.empty(m)
        sigma = self.params.sigma
        ys, zs = self._ys, self._zs
        d = self._d
        ylast, zlast = self._y, self._z
        for j in range(len(bounds) - 1):
            a, b = bounds[j], bounds[j + 1]
            if a == b:
                continue
            if j > 0:                                   # a reversal at the sample before a
                self._push(ylast, zlast)
                d = -d
            n = self._n
            # pieces of this monotone segment, split where y crosses parent reversals
            while n > 3 and (yl[b - 1] - ys[n - 2]) * d >= 0.0:
                thr = ys[n - 2]
                # first index in [a, b) with d*(y - thr) >= 0; d*y is non-decreasing here
                if d > 0:
                    c = a + int(np.searchsorted(y[a:b], thr, side="left"))
                else:
                    c = a + int(np.searchsorted(-y[a:b], -thr, side="left"))
                yref[a:c] = ys[n - 1]
                zref[a:c] = zs[n - 1]
                dref[a:c] = d
                a = c
                n -= 2
            self._n = n
            yref[a:b] = ys[n - 1]
            zref[a:b] = zs[n - 1]
            dref[a:b] = d
            ylast = yl[b - 1]
            zlast = zs[n - 1] + d * -math.expm1(-sigma * d * (ylast - ys[n - 1]))
        self._d = d
        self._y = ylast
        self._z = zlast
        with np.errstate(invalid="ignore"):
            arg = -sigma * dref * (y - yref)
        arg = np.where(np.isnan(arg), -np.inf, arg)   # y - (±∞) already gives ∓∞; guard inf·0
        return zref + dref * -np.expm1(arg)

    def input_v(self, y_um: ArrayLike) -> NDArray[np.float64]:
        """Advance along y and return the input u (V) that produces it, vectorised (eq. 2.8)."""
        self._check_known()
        y = np.asarray(y_um, dtype=float).ravel()
        return self.params.input_v(y, self.evaluate(y))

    def feedforward_trajectory_v(self, y_d_um: ArrayLike) -> NDArray[np.float64]:
        """u_ff along a whole desired trajectory (§2.6); same as `feedforward_v` per sample."""
        return self.input_v(y_d_um)

    def hysteretic_v(self, y_um: ArrayLike) -> NDArray[np.float64]:
        """Advance along y and return u_h (V), the part compensation subtracts (§2.5)."""
        self._check_known()
        y = np.asarray(y_um, dtype=float).ravel()
        return self.params.hysteretic_v(y, self.evaluate(y))


# --- files -------------------------------------------------------------------
@dataclass
class ModelFile:
    """A saved model: the parameters and what produced them (fit report, source)."""

    params: DahlParams
    meta: dict[str, Any] = field(default_factory=dict)


def save_model(path: str | Path, params: DahlParams, meta: dict[str, Any] | None = None) -> Path:
    """Write a versioned JSON model file; returns the path."""
    p = Path(path)
    doc = {"format": MODEL_FORMAT, "version": MODEL_VERSION,
           "units": {"u": "V", "y": "um", "k": "um/V", "sigma": "1/um", "h_i": "V/um^i"},
           "params": params.to_dict(), "meta": meta or {}}
    p.write_text(json.dumps(doc, indent=2, sort_keys=False, default=numpy_json_default) + "\n", encoding="utf-8")
    return p


def numpy_json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for the numpy values our files hold (scalars and arrays)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"cannot store {type(o).__name__} in a JSON file")


def load_model(path: str | Path) -> ModelFile:
    """Read a model file written by `save_model`; errors name the file and the bad key."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"model file {p} does not exist") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"model file {p} is not valid JSON: {e}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"model file {p}: top level must be an object")
    if doc.get("format") != MODEL_FORMAT:
        raise ConfigError(f"model file {p}: 'format' is {doc.get('format')!r}, expected {MODEL_FORMAT!r}")
    version = doc.get("version")
    if version != MODEL_VERSION:
        raise ConfigError(f"model file {p}: 'version' {version!r} is not supported (this build reads "
                          f"version {MODEL_VERSION})")
    if "params" not in doc or not isinstance(doc["params"], dict):
        raise ConfigError(f"model file {p}: missing 'params' object")
    try:
        params = DahlParams.from_dict(doc["params"])
    except ConfigError as e:
        raise ConfigError(f"model file {p}: {e}") from None
    meta = doc.get("meta", {})
    return ModelFile(params=params, meta=meta if isinstance(meta, dict) else {})
