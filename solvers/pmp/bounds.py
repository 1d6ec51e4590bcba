"""The input bounds of the PMP backends: gaps, the fraction-to-boundary rule, the barrier's terms.

U is (nu, N), one column per stage; an infinite bound has an infinite gap and adds nothing
to the barrier b1(u) + b2(u) = Σ_j log(u(j) − lbu(j)) + Σ_j log(ubu(j) − u(j)).
"""

from __future__ import annotations

import numpy as np

FRACTION_TO_BOUNDARY = 0.995  # a step may close at most this fraction of the gap to a bound
EPS = np.finfo(float).eps
PUSH = 1e-2  # a guess on or beyond a bound starts this far inside (relative to the bound width)


class InputBounds:
    """lbu ≤ u ≤ ubu, kept strictly inside by the PMP iterations."""

    def __init__(self, lbu: np.ndarray, ubu: np.ndarray) -> None:
        self.lbu, self.ubu = np.asarray(lbu, float), np.asarray(ubu, float)
        self.has_lb, self.has_ub = np.isfinite(self.lbu), np.isfinite(self.ubu)
        # Columns (nu, 1) against U (nu, N), built once: these run on every closed-loop step.
        self._lb = np.where(self.has_lb, self.lbu, -np.inf)[:, None]
        self._ub = np.where(self.has_ub, self.ubu, np.inf)[:, None]
        width = np.where(self.has_lb & self.has_ub, self.ubu - self.lbu, 1.0)[:, None]
        self._pushed = (self._lb + PUSH * width, self._ub - PUSH * width)

    def gaps(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return U - self._lb, self._ub - U

    def projection_box(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(low, high): U less / plus FRACTION_TO_BOUNDARY of its gaps, the box of a projected search path from U."""
        lo, hi = self.gaps(U)
        return U - FRACTION_TO_BOUNDARY * lo, U + FRACTION_TO_BOUNDARY * hi

    def strictly_inside(self, U: np.ndarray) -> bool:
        return bool((U > self._lb).all() and (U < self._ub).all())

    def max_step(self, U: np.ndarray, d: np.ndarray, fraction: float = FRACTION_TO_BOUNDARY) -> float:
        """The largest step ≤ 1 along d that closes at most ``fraction`` of every gap to a bound."""
        lo, hi = self.gaps(U)
        with np.errstate(divide="ignore", invalid="ignore"):
            limits = np.concatenate([np.where(d < 0, lo / -d, np.inf).ravel(), np.where(d > 0, hi / d, np.inf).ravel()])
        return float(min(1.0, fraction * np.min(limits, initial=np.inf)))

    def push_inside(self, U: np.ndarray) -> np.ndarray:
        """The guess (a new array) with entries on or beyond a bound moved strictly inside."""
        if self.strictly_inside(U):
            return np.array(U, dtype=float)
        U = np.where(U <= self._lb, self._pushed[0], U)
        return np.where(U >= self._ub, self._pushed[1], U)

    def barrier_derivatives(self, U: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        """−γ ∇(b1 + b2) and its (diagonal) Jacobian γ (1/(u − lb)² + 1/(ub − u)²), infinite bounds adding 0."""
        lo, hi = self.gaps(U)
        return gamma / hi - gamma / lo, gamma / lo**2 + gamma / hi**2

    def rounding(self, U: np.ndarray, gamma: float) -> np.ndarray:
        """The rounding error of H_ω's barrier part, γ·10·eps·|u|/gap² per bound: its attainable accuracy."""
        lo, hi = self.gaps(U)
        with np.errstate(divide="ignore", invalid="ignore"):
            size = 10 * EPS * (np.abs(U) + np.where(self.has_lb, np.abs(self.lbu), 0)[:, None]
                               + np.where(self.has_ub, np.abs(self.ubu), 0)[:, None])
            return gamma * size * (1 / lo**2 + 1 / hi**2)

    def bound_multipliers(self, U: np.ndarray, gamma: float) -> np.ndarray:
        """γ/(ubu − u) − γ/(u − lbu): the barrier's estimate of the bound multipliers (IPOPT's sign)."""
        lo, hi = self.gaps(U)
        with np.errstate(divide="ignore"):
            return gamma / hi - gamma / lo
