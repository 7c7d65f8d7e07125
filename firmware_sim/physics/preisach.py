"""Preisach hysteresis operator with a parametric, analytic Everett function.

Relays γ_αβ (α >= β) switch on at α and off at β; the output is the weight of the relays that
are on. With the density μ(α, β) = Σ_j c_j f_j(α) f_j(β), f_j = F_j', the Everett function
(the weight of the triangle β <= β' <= α' <= α) is analytic:

    E(α, β) = Σ_j c_j/2 · (F_j(α) - F_j(β))²,       F_j(V) = tanh((V - v_j)/w_j)

(each term is a rank-one density, so the minor loops of a wide term follow Rayleigh's law:
loop width ∝ amplitude²). The memory is the stack of dominant alternating extrema
(u_r, y_r). Ascending from the last minimum m: y = y(m) + E(u, m); descending from the last
maximum M: y = y(M) - E(M, u). When the input passes the previous extremum of the opposite
kind, the last minimum-maximum pair is removed (wiping-out) and the branch continues from
the parent's reversal point, as if the minor loop never happened. Every minor loop between
the same two inputs has the same shape (congruency) because its output changes are Everett
differences of those inputs alone. Each update pops at most what earlier updates pushed, so
the cost is amortised O(1) per sample.

The bottom of the stack is a fictitious minimum at v_min (all relays off, y = 0) under a
fictitious maximum at v_max, which can never be wiped out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class Preisach:
    def __init__(self, weight_um: Sequence[float], center_v: Sequence[float],
                 width_v: Sequence[float], v_min: float, v_max: float, v0: float) -> None:
        self.terms = [(c / 2.0, v, 1.0 / w) for c, v, w in zip(weight_um, center_v, width_v)]
        self.v_min = v_min
        self.v_max = v_max
        # stack of (input V, output µm) at the dominant extrema; index 0 max, 1 min, 2 max ...
        self.stack: list[tuple[float, float]] = [(v_max, self.everett(v_max, v_min)), (v_min, 0.0)]
        self.ascending = True
        self.u = v_min
        self.y = 0.0
        self._f_top = self._f(v_min)  # F_j at the input of the top of the stack
        self._f_u = self._f(v_min)  # F_j at the present input
        self.update(min(max(v0, v_min), v_max))

    def everett(self, alpha: float, beta: float) -> float:
        """E(α, β) in µm: the output gained ascending from β to α (α >= β)."""
        e = 0.0
        th = math.tanh
        for half_c, v, inv_w in self.terms:
            d = th((alpha - v) * inv_w) - th((beta - v) * inv_w)
            e += half_c * d * d
        return e

    def _f(self, u: float) -> list[float]:
        """F_j(u) for every term."""
        th = math.tanh
        return [th((u - v) * inv_w) for _, v, inv_w in self.terms]

    def update(self, u: float) -> float:
        """Move the input to u (V, actuator); returns the output (µm)."""
        if u > self.v_max:
            u = self.v_max
        elif u < self.v_min:
            u = self.v_min
        if u == self.u:
            return self.y
        th = math.tanh
        return self._advance(u, [th((u - v) * inv_w) for _, v, inv_w in self.terms])

    def _advance(self, u: float, fu: list[float]) -> float:
        """Memory update to the (clamped) input u, whose F_j(u) are fu."""
        if u == self.u:
            return self.y
        stack = self.stack
        if u > self.u:
            if not self.ascending:
                stack.append((self.u, self.y))  # the turning point is a new minimum
                self.ascending = True
                self._f_top = self._f_u
            while len(stack) >= 4 and u >= stack[-2][0]:
                del stack[-2:]  # wiped out: minimum and the maximum it hung from
                self._f_top = self._f(stack[-1][0])
            sign = 1.0
        else:
            if self.ascending:
                stack.append((self.u, self.y))  # the turning point is a new maximum
                self.ascending = False
                self._f_top = self._f_u
            while len(stack) >= 5 and u <= stack[-2][0]:
                del stack[-2:]
                self._f_top = self._f(stack[-1][0])
            sign = -1.0
        # y = y_r ± E: Σ c_j/2 (F_j(u) - F_j(u_r))², F_j(u_r) cached for the top of the stack
        e = 0.0
        for (half_c, _, _), a, b in zip(self.terms, fu, self._f_top):
            d = a - b
            e += half_c * d * d
        y = stack[-1][1] + sign * e
        self._f_u = fu
        self.u = u
        self.y = y
        return y

    def update_block(self, u: np.ndarray) -> np.ndarray:
        """``update`` over an array: the same memory rules, vectorised on monotone runs.

        The input is cut into maximal monotone runs; inside a run the output is
        y_r ± E(u, u_r) from the top of the stack, and the stack only changes where the input
        crosses a remembered extremum (found by binary search). Agrees with calling
        ``update`` sample by sample to rounding (numpy's and math's tanh may differ by an ulp).
        F_j(u) is always numpy's tanh here, so the result does not depend on how a signal is
        cut into blocks, whichever path a block takes.
        """
        u = np.clip(np.asarray(u, dtype=float), self.v_min, self.v_max)
        n = u.size
        out = np.empty(n)
        if n == 0:
            return out
        f_all = [np.tanh((u - v) * inv_w) for _, v, inv_w in self.terms]
        sgn = np.sign(np.diff(np.concatenate([[self.u], u])))
        nz = np.flatnonzero(sgn)
        if nz.size == 0:
            out[:] = self.y
            return out
        # samples that do not move the input belong to the run they sit in
        fill = np.zeros(n, dtype=np.int64)
        fill[nz] = nz
        np.maximum.accumulate(fill, out=fill)
        direction = sgn[fill]
        direction[: nz[0]] = 1.0 if self.ascending else -1.0
        starts = np.concatenate([[0], np.flatnonzero(direction[1:] != direction[:-1]) + 1, [n]])
        if starts.size > n // 16 + 2:  # short runs: the scalar loop is cheaper
            adv = self._advance
            fl = [f.tolist() for f in f_all]
            return np.array([adv(x, list(fs)) for x, *fs in zip(u.tolist(), *fl)])
        terms = self.terms
        stack = self.stack
        for a, b in zip(starts[:-1], starts[1:]):
            seg = u[a:b]
            up = direction[a] > 0
            if up != self.ascending:
                stack.append((self.u, self.y))  # turning point
                self.ascending = up
                self._f_top = self._f_u
            fseg = [f[a:b] for f in f_all]
            i = 0
            while i < seg.size:
                if up:
                    thr = stack[-2][0] if len(stack) >= 4 else math.inf
                    j = int(np.searchsorted(seg, thr, side="left")) if thr != math.inf else seg.size
                else:
                    thr = stack[-2][0] if len(stack) >= 5 else -math.inf
                    j = int(np.searchsorted(-seg, -thr, side="left")) if thr != -math.inf else seg.size
                j = max(j, i)
                if j > i:
                    e = np.zeros(j - i)
                    for (half_c, _, _), fa, fb in zip(terms, fseg, self._f_top):
                        d = fa[i:j] - fb
                        e += half_c * d * d
                    out[a + i: a + j] = stack[-1][1] + (e if up else -e)
                    i = j
                if i < seg.size:  # seg[i] passes the remembered extremum: wipe out
                    del stack[-2:]
                    self._f_top = self._f(stack[-1][0])
            self.u = float(seg[-1])
            self.y = float(out[b - 1])
            self._f_u = [float(f[-1]) for f in fseg]
        return out

    @property
    def depth(self) -> int:
        """Number of remembered reversal points beyond the two fictitious ones."""
        return len(self.stack) - 2
