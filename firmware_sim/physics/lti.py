"""Exact zero-order-hold discretisation of the twin's linear section, in modal form.

Everything after the hysteresis operator is linear and time-invariant (relaxation bank ->
mechanics -> sensor electronics). Its input (the static hysteretic output) changes only at
sample instants, because the DAC holds its code for a whole sample; so the ZOH
discretisation is exact, at any sample rate, including rates where the 5–6 kHz modes lie
above the Nyquist frequency (the samples then alias, exactly as a real ADC's would).

The continuous system ẋ = A x + B u is diagonalised (its poles are distinct), and each mode
ξ_i' = μ_i ξ_i + β_i u is discretised on its own:

    ξ_i[k+1] = λ_i ξ_i[k] + γ_i u[k],   λ_i = exp(μ_i dt),   γ_i = (λ_i - 1)/μ_i · β_i

which is the matrix exponential of A in its eigenbasis. Of each complex-conjugate pair only
one mode is kept, and its output weight doubled (the output is the real part).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class StateSpace:
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray


def cascade(*systems: StateSpace) -> StateSpace:
    """Series connection: the output of each system feeds the input of the next."""
    s = systems[0]
    for t in systems[1:]:
        n1, n2 = s.a.shape[0], t.a.shape[0]
        a = np.block([[s.a, np.zeros((n1, n2))], [t.b @ s.c, t.a]])
        b = np.vstack([s.b, t.b @ s.d])
        c = np.hstack([t.d @ s.c, t.c])
        d = t.d @ s.d
        s = StateSpace(a, b, c, d)
    return s


def zoh(ss: StateSpace, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference ZOH discretisation (Φ, Γ) by the augmented matrix exponential."""
    n, m = ss.b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = ss.a
    aug[:n, n:] = ss.b
    e = expm(aug * dt_s)
    return e[:n, :n], e[:n, n:]


@dataclass(frozen=True)
class ModalZoh:
    lam: np.ndarray  # (k,) complex: per-sample mode multipliers
    gain: np.ndarray  # (k, m) complex: input gains
    out: np.ndarray  # (p, k) complex: output weights (conjugate pairs already doubled)
    feedthrough: np.ndarray  # (p, m) real
    is_real: np.ndarray  # (k,) bool: real pole (its λ, gains and output weights are real)

    def steady_state(self, u: np.ndarray) -> np.ndarray:
        """Modal state at rest under the constant input u."""
        return (self.gain @ u) / (1.0 - self.lam)


def modal_zoh(ss: StateSpace, dt_s: float) -> ModalZoh:
    mu, vec = np.linalg.eig(ss.a)
    cond = np.linalg.cond(vec)
    if not np.isfinite(cond) or cond > 1e10:
        raise ValueError(f"linear section is not safely diagonalisable (eigenvector condition {cond:.3g})")
    beta = np.linalg.solve(vec, ss.b.astype(complex))
    cv = ss.c @ vec
    keep: list[int] = []
    scale: list[float] = []
    for i, m in enumerate(mu):
        if abs(m.imag) <= 1e-9 * abs(m):
            keep.append(i)
            scale.append(1.0)
        elif m.imag > 0:
            keep.append(i)
            scale.append(2.0)
    idx = np.array(keep)
    lam = np.exp(mu[idx] * dt_s)
    gain = ((lam - 1.0) / mu[idx])[:, None] * beta[idx]
    out = cv[:, idx] * np.array(scale)
    is_real = np.array(scale) == 1.0
    # a real pole has a real eigenvector: remove the rounding-level imaginary parts
    lam[is_real] = lam[is_real].real
    gain[is_real] = gain[is_real].real
    out[:, is_real] = out[:, is_real].real
    return ModalZoh(lam=lam, gain=gain, out=out, feedthrough=np.asarray(ss.d, dtype=float),
                    is_real=is_real)
