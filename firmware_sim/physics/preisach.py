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
        self.update(min(max(v0, v_min), v_max))

    def everett(self, alpha: float, beta: float) -> float:
        """E(α, β) in µm: the output gained ascending from β to α (α >= β)."""
        e = 0.0
        th = math.tanh
        for half_c, v, inv_w in self.terms:
            d = th((alpha - v) * inv_w) - th((beta - v) * inv_w)
            e += half_c * d * d
        return e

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
            while len(stack) >= 4 and u >= stack[-2][0]:
                del stack[-2:]  # wiped out: minimum and the maximum it hung from
            um, ym = stack[-1]
            y = ym + self.everett(u, um)
        else:
            if self.ascending:
                stack.append((self.u, self.y))  # the turning point is a new maximum
                self.ascending = False
            while len(stack) >= 5 and u <= stack[-2][0]:
                del stack[-2:]
            uM, yM = stack[-1]
            y = yM - self.everett(uM, u)
        self.u = u
        self.y = y
        return y

    @property
    def depth(self) -> int:
        """Number of remembered reversal points beyond the two fictitious ones."""
        return len(self.stack) - 2
