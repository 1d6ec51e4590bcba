"""Objective bounds J_j ≤ δ_j (LO stage 2, (18b)) and state equalities (the terminal set (27)) for the PMP
backends: an augmented-Lagrangian outer loop (the method of multipliers).

Objective bounds: minimise Φ + Σ_j (max(0, ν_j + ρ(J_j − δ_j))² − ν_j²)/(2ρ) by Newton, then
ν_j ← max(0, ν_j + ρ(J_j − δ_j)), until |max(J_j − δ_j, −ν_j/ρ)| ≤ ``al_tol``·max(1, |δ_j|);
ρ starts at ``al_rho`` and grows ×10 whenever that violation falls by less than 4×.

State equalities lb = ub = z̄ (ξ̃_N = 0 in the error coordinates; a log-barrier cannot express them):
Φ gains μᵀg + (ρ_x/2)‖g‖², g = z − z̄ (solvers.pmp.states), then μ ← μ + ρ_x g, until
‖g‖∞ ≤ ``al_tol``·max(1, |z̄|) (1e-9: the terminal states within 1e-9 of the set move the objective by
~1e-9·|μ| ~ 1e-5, 1e-10 relative, far below the barrier's bias); ρ_x starts at ``al_rho_states`` and
grows ×10 alike. μ starts from the guess's lam_z (the previous solve's, shifted) where it has one.
Both sets are updated after each inner solve, which stops when both are within tolerance; a penalty grows only
while its own violation is above tolerance (ρ_x grew ×10 per outer iteration while ν alone converged). In
warm starts the inner solve itself moves μ: each Newton iteration is the KKT step in (U, μ)
(solvers.pmp.functions.Functions.kkt_step) and it ends only with ‖g‖∞ ≤ ``al_tol``, so one outer iteration
usually suffices (paper-ws-terminal: median 3 Newton iterations per step, against 13 over ~15 outer iterations
with μ fixed, each cutting ‖g‖ by ~4.2, just above the ×10 rule's factor 4). Beside objective bounds (LO stage 2)
the active bounds are rows of that KKT system too and ν moves with μ (Δν): the first-order ν ← ν + ρ(J − δ)
alone needed ρ up to 1e10 … 1e13 to bring ν from 0 to the 1e6 … 1e7 that J1 ≤ J1* + ε, ε ~ 1e-5, takes
(paper-lo-terminal), and failed.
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
    """Method of multipliers on J_j ≤ δ_j (18b) and z = z̄, ν and μ from the guess (the previous solve)."""
    states = fun.states
    _start(fun, theta, guess, o)
    total = 0
    cold = guess.lam_dyn is None
    restart = states.equalities and theta.kkt and not cold  # a warm start: restarted once (below)
    start = U
    scale = np.maximum(1.0, np.abs(theta.delta))
    previous = previous_x = np.inf
    for _ in range(o.al_max_outer):
        U, status, iters, ok = newton_homotopy(fun, U, theta, o, cold)
        total += iters
        cold = False
        if not ok and restart:
            # A warm start beside state equalities that Newton at γ did not solve: solved again from the guess along
            # the barrier homotopy (γ from gamma_init, as a cold start; the KKT steps kept), which takes the inputs
            # the shifted plan holds at their bounds (gaps 1e-9 … 1e-3) back inside first. On paper-lo-terminal's
            # failed warm starts (step 3: z_N 0.82 off the set) it converged in 74 iterations where the warm start
            # took 165; at N = 20 (40 steps) stage 1 failed 38 of 40, with this (and the projected path) 2.
            _start(fun, theta, guess, o)
            U, status, iters, ok = newton_homotopy(fun, start, theta, o, True)
            total += iters
            restart = False
        if not ok:
            return U, status, total, False
        violation = violation_x = 0.0
        if fun.bounded:
            g = fun.objectives(U, theta)[list(fun.bounded)] - theta.delta
            violation = float(np.max(np.abs(np.maximum(g, -theta.nu / theta.rho)) / scale))
            theta.nu = np.maximum(0.0, theta.nu + theta.rho * g)
        if states.equalities:
            Z = fun.residual(U, theta, o.gamma)[2]
            violation_x = states.violation(Z)
            theta.mu = theta.mu + theta.rho_x * states.residual(Z).T
        if violation <= o.al_tol and violation_x <= o.al_tol:
            return U, "converged", total, True
        if violation > o.al_tol and violation > SLOW * previous:  # too slow: a stiffer penalty
            theta.rho *= 10.0
        if violation_x > o.al_tol and violation_x > SLOW * previous_x:
            theta.rho_x *= 10.0
        previous, previous_x = violation, violation_x
    return U, "maximum outer iterations", total, False


def _start(fun: Functions, theta: Theta, guess: Guess, o: "PMPOptions") -> None:
    """The multipliers ν, μ from the guess (the previous solve's) and the initial penalties ρ, ρ_x."""
    nu0 = guess.nu if guess.nu is not None and len(guess.nu) == len(theta.delta) else np.zeros(len(theta.delta))
    theta.nu = np.maximum(0.0, np.asarray(nu0, float))
    theta.rho = o.al_rho
    if fun.states.equalities:
        theta.mu = fun.states.initial_multipliers(guess.lam_z, len(theta.x0))
        theta.rho_x = o.al_rho_states
