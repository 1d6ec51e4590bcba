"""Objective bounds J_j ≤ δ_j (LO stage 2, (18b)) for the PMP backends: an augmented-Lagrangian outer loop.

Minimise Φ + Σ_j (max(0, ν_j + ρ(J_j − δ_j))² − ν_j²)/(2ρ) by Newton, then
ν_j ← max(0, ν_j + ρ(J_j − δ_j)), until |max(J_j − δ_j, −ν_j/ρ)| ≤ ``al_tol``·max(1, |δ_j|);
ρ starts at ``al_rho`` and grows ×10 whenever that violation falls by less than 4×.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from problems.ocp import Guess
from solvers.pmp.functions import Functions, Theta
from solvers.pmp.newton import newton_homotopy

if TYPE_CHECKING:
    from solvers.pmp import PMPOptions

SLOW = 0.25  # a violation that falls by less than this factor stiffens the penalty


def augmented_lagrangian(fun: Functions, U: np.ndarray, theta: Theta, guess: Guess, o: "PMPOptions") -> tuple:
    """Method of multipliers on J_j ≤ δ_j (18b), ν from the guess (the previous stage-2 solve)."""
    nu0 = guess.nu if guess.nu is not None and len(guess.nu) == len(theta.delta) else np.zeros(len(theta.delta))
    theta.nu = np.maximum(0.0, np.asarray(nu0, float))
    theta.rho = o.al_rho
    total = 0
    cold = guess.lam_dyn is None
    scale = np.maximum(1.0, np.abs(theta.delta))
    previous = np.inf
    for _ in range(o.al_max_outer):
        U, status, iters, ok = newton_homotopy(fun, U, theta, o, cold)
        total += iters
        cold = False
        if not ok:
            return U, status, total, False
        g = fun.objectives(U, theta)[list(fun.bounded)] - theta.delta
        violation = float(np.max(np.abs(np.maximum(g, -theta.nu / theta.rho)) / scale))
        theta.nu = np.maximum(0.0, theta.nu + theta.rho * g)
        if violation <= o.al_tol:
            return U, "converged", total, True
        if violation > SLOW * previous:  # too slow: a stiffer penalty
            theta.rho *= 10.0
        previous = violation
    return U, "maximum outer iterations", total, False
