"""Preisach hysteresis operator with a density concentrated near the diagonal.

Relays γ_αβ (α >= β) switch on at α and off at β; the output is the weight of the relays that
are on. The density is a sum of terms that fall off away from the diagonal α = β over a few
volts and are weighted along it by an exponential in the relay's centre (α + β)/2 (V, actuator):

    μ(α, β) = Σ_j c_j · exp(κ_j·(α + β)) · (1 + ρ_j·r/λ_j) · exp(-r/λ_j),      r = α - β

Narrow relays dominate, as in a stack whose domains switch over a few volts each: after a
reversal the output slope grows from the reversible slope by the integral of μ across the
reversal, the linear + saturating shape of a Dahl-like reversal curve. ρ >= 0 is a shoulder:
ρ = 0 a pure exponential fall-off, ρ = 1 flat at the diagonal, ρ > 1 a ridge just off it (the
thesis's stage looks like ρ ≈ 1). κ tilts the loop width along the range (asymmetry). With
s = 2κ, a = κ - 1/λ, b = κ + 1/λ, d = α - β, A = expm1(s d), B = expm1(a d) the Everett
function (the weight of the triangle β <= β' <= α' <= α) is analytic:

    G = (A/s - B/a)/b                                   (the exp(-r/λ) part)
    E(α, β) = Σ_j c_j·exp(s_j β)·[G + (ρ_j/λ_j)·(G - (d·(1 + B) - B/a)/a)/b]

(the r-weighted part is -∂/∂(1/λ) of the first). Written from the reversal point u_r with
d = |u - u_r|: ascending (β = u_r) exp(s β) = exp(s u_r); descending (α = u_r) it is
exp(s u_r)/(1 + A). The memory is the stack of dominant alternating extrema (u_r, y_r).
Ascending from the last minimum m: y = y(m) + E(u, m); descending from the last maximum M:
y = y(M) - E(M, u). When the input passes the previous extremum of the opposite kind, the
last minimum-maximum pair is removed (wiping-out) and the branch continues from the parent's
reversal point, as if the minor loop never happened. Every minor loop between the same two
inputs has the same shape (congruency) because its output changes are Everett differences of
those inputs alone. Each update pops at most what earlier updates pushed, so the cost is
amortised O(1) per sample: two expm1 per term, c_j·exp(s_j u_r) cached for the top of the stack.

The bottom of the stack is a fictitious minimum at v_min (all relays off, y = 0) under a
fictitious maximum at v_max, which can never be wiped out. The reversible (anhysteretic) part
of the strain is not here: the twin adds it as a polynomial of the input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

_TINY = 1e-9  # |s| or |a| below this (1/V) is nudged to it: expm1(x d)/x -> d, error < 1e-7 relative


def _nudge(x: float) -> float:
    return x if abs(x) >= _TINY else math.copysign(_TINY, x if x != 0.0 else 1.0)


class Preisach:
    def __init__(self, density_um_per_v2: Sequence[float], skew_per_v: Sequence[float],
                 decay_v: Sequence[float], shoulder: Sequence[float], v_min: float, v_max: float,
                 v0: float) -> None:
        # per term: (c, s, 1/s, a, 1/a, 1/b, ρ/λ)
        self.terms: list[tuple[float, float, float, float, float, float, float]] = []
        for c, kappa, lam, rho in zip(density_um_per_v2, skew_per_v, decay_v, shoulder):
            s = _nudge(2.0 * kappa)
            a = _nudge(kappa - 1.0 / lam)
            b = kappa + 1.0 / lam
            self.terms.append((c, s, 1.0 / s, a, 1.0 / a, 1.0 / b, rho / lam))
        self.v_min = v_min
        self.v_max = v_max
        # stack of (input V, output µm) at the dominant extrema; index 0 max, 1 min, 2 max ...
        self.stack: list[tuple[float, float]] = [(v_max, self.everett(v_max, v_min)), (v_min, 0.0)]
        self.ascending = True
        self.u = v_min
        self.y = 0.0
        self._k_top = self._k(v_min)  # K_j at the input of the top of the stack
        self.update(min(max(v0, v_min), v_max))

    def _k(self, u_r: float) -> list[float]:
        """c_j·exp(s_j u_r) for every term."""
        ex = math.exp
        return [t[0] * ex(t[1] * u_r) for t in self.terms]

    def _e(self, k_top: list[float], d: float, up: bool) -> float:
        """Σ_j of the Everett term at distance d >= 0 from the reversal point (scalar)."""
        em = math.expm1
        e = 0.0
        for (_, s, i_s, a, i_a, i_b, rl), k in zip(self.terms, k_top):
            ea = em(s * d)
            eb = em(a * d)
            g = (ea * i_s - eb * i_a) * i_b
            f = g + rl * (g - (d * (1.0 + eb) - eb * i_a) * i_a) * i_b
            e += k * f if up else k * f / (1.0 + ea)
        return e

    def everett(self, alpha: float, beta: float) -> float:
        """E(α, β) in µm: the output gained ascending from β to α (α >= β)."""
        return self._e(self._k(beta), alpha - beta, True)

    def update(self, u: float) -> float:
        """Move the input to u (V, actuator); returns the output (µm)."""
        if u > self.v_max:
            u = self.v_max
        elif u < self.v_min:
            u = self.v_min
        if u == self.u:
            return self.y
        stack = self.stack
        if u > self.u:
            if not self.ascending:
                stack.append((self.u, self.y))  # the turning point is a new minimum
                self.ascending = True
                self._k_top = self._k(self.u)
            if len(stack) >= 4 and u >= stack[-2][0]:
                while len(stack) >= 4 and u >= stack[-2][0]:
                    del stack[-2:]  # wiped out: minimum and the maximum it hung from
                self._k_top = self._k(stack[-1][0])
            u_r, y_r = stack[-1]
            y = y_r + self._e(self._k_top, u - u_r, True)
        else:
            if self.ascending:
                stack.append((self.u, self.y))  # the turning point is a new maximum
                self.ascending = False
                self._k_top = self._k(self.u)
            if len(stack) >= 5 and u <= stack[-2][0]:
                while len(stack) >= 5 and u <= stack[-2][0]:
                    del stack[-2:]
                self._k_top = self._k(stack[-1][0])
            u_r, y_r = stack[-1]
            y = y_r - self._e(self._k_top, u_r - u, False)
        self.u = u
        self.y = y
        return y

    def update_block(self, u: np.ndarray) -> np.ndarray:
        """``update`` over an array: the same memory rules, the Everett terms vectorised.

        Pass 1 runs the memory on the input alone (the stack's inputs do not depend on the
        outputs): for every sample, the reversal point it hangs from and the direction; wipe-out
        points are found by binary search inside long monotone runs. Pass 2 evaluates every
        sample's Everett term in one numpy expression. Pass 3 adds them to the outputs at the
        reversal points, in order. Every sample's arithmetic is the same whatever block it sits
        in, so the result does not depend on how a signal is cut into blocks; it agrees with
        calling ``update`` sample by sample to rounding (numpy's and math's exp differ by ulps).
        """
        u = np.clip(np.asarray(u, dtype=float), self.v_min, self.v_max)
        n = u.size
        out = np.empty(n)
        if n == 0:
            return out
        ul = u.tolist()
        sgn_step = np.sign(np.diff(np.concatenate([[self.u], u])))
        nz = np.flatnonzero(sgn_step)
        if nz.size == 0:
            out[:] = self.y
            return out
        # samples that do not move the input belong to the run they sit in
        fill = np.zeros(n, dtype=np.int64)
        fill[nz] = nz
        np.maximum.accumulate(fill, out=fill)
        direction = sgn_step[fill]
        direction[: nz[0]] = 1.0 if self.ascending else -1.0
        starts = np.concatenate([[0], np.flatnonzero(direction[1:] != direction[:-1]) + 1, [n]]).tolist()

        # pass 1: the memory on the input. yext = outputs of the stack entries, then the present
        # output, then this block's outputs; src indexes it.
        ns = len(self.stack)
        su = [p[0] for p in self.stack]
        src = list(range(ns))
        yext = np.empty(ns + 1 + n)
        yext[:ns] = [p[1] for p in self.stack]
        yext[ns] = self.y
        seg_a: list[int] = []  # segments: samples [a, b) hang from one reversal point
        seg_src: list[int] = []
        seg_u: list[float] = []
        seg_up: list[bool] = []
        ascending = self.ascending
        prev_src = ns
        prev_u = self.u
        for a, b in zip(starts[:-1], starts[1:]):
            up = direction[a] > 0
            if up != ascending:
                su.append(prev_u)  # turning point
                src.append(prev_src)
                ascending = up
            i = a
            while i < b:
                if up:
                    thr = su[-2] if len(su) >= 4 else math.inf
                else:
                    thr = su[-2] if len(su) >= 5 else -math.inf
                if b - i > 16:
                    seg = u[i:b]
                    if up:
                        j = i + int(np.searchsorted(seg, thr, side="left")) if thr != math.inf else b
                    else:
                        j = i + int(np.searchsorted(-seg, -thr, side="left")) if thr != -math.inf else b
                else:
                    j = i
                    if up:
                        while j < b and ul[j] < thr:
                            j += 1
                    else:
                        while j < b and ul[j] > thr:
                            j += 1
                if j > i:
                    seg_a.append(i)
                    seg_src.append(src[-1])
                    seg_u.append(su[-1])
                    seg_up.append(up)
                    i = j
                if i < b:  # u[i] passes the remembered extremum: wipe out
                    del su[-2:]
                    del src[-2:]
            prev_u = ul[b - 1]
            prev_src = ns + b  # yext index of sample b - 1
        seg_a.append(n)

        # pass 2: every sample's Everett term from its reversal point
        lens = np.diff(seg_a)
        anc = np.repeat(np.array(seg_u), lens)
        upm = np.repeat(np.array(seg_up), lens)
        sg = np.where(upm, 1.0, -1.0)
        d = sg * (u - anc)
        e = np.zeros(n)
        for c, s, i_s, a, i_a, i_b, rl in self.terms:
            k = c * np.exp(s * anc)
            ea = np.expm1(s * d)
            eb = np.expm1(a * d)
            g = (ea * i_s - eb * i_a) * i_b
            f = g + rl * (g - (d * (1.0 + eb) - eb * i_a) * i_a) * i_b
            e += np.where(upm, k * f, k * f / (1.0 + ea))
        se = sg * e

        # pass 3: y = y_r ± E, in order (a reversal point's output is an earlier sample's)
        if len(seg_src) > n // 16 + 2:
            yl = yext.tolist()
            sel = se.tolist()
            for si, (a, b) in enumerate(zip(seg_a[:-1], seg_a[1:])):
                base = yl[seg_src[si]]
                for k in range(a, b):
                    yl[ns + 1 + k] = base + sel[k]
            yext = np.array(yl)
        else:
            for si, (a, b) in enumerate(zip(seg_a[:-1], seg_a[1:])):
                yext[ns + 1 + a: ns + 1 + b] = yext[seg_src[si]] + se[a:b]
        out[:] = yext[ns + 1:]
        self.stack = [(x, float(yext[i])) for x, i in zip(su, src)]
        self.ascending = ascending
        self.u = ul[-1]
        self.y = float(out[-1])
        self._k_top = self._k(su[-1])
        return out

    @property
    def depth(self) -> int:
        """Number of remembered reversal points beyond the two fictitious ones."""
        return len(self.stack) - 2
