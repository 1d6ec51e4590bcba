"""Newton on the stationarity conditions H_ω(U) = 0 (17e), with the barrier homotopy.

The exact Jacobian by AD (Φ's Hessian), equilibrated, with a diagonal shift when it is not
positive definite, the fraction-to-boundary rule (U stays strictly inside the bounds) and an
Armijo backtracking line search on Φ. From a cold start the barrier weight decreases
geometrically, ``gamma_init``, ``gamma_init``·``gamma_factor``, … down to γ; a warm start
solves at γ directly. Converged: |H_ω| ≤ ``tol``·max(1, ‖∇f‖∞) (scaled with the level)
plus the barrier term's rounding error, or a Newton step below STEP_TOL relative, or a
predicted decrease of Φ below 1e3·eps·|Φ|.
"""

from __future__ import annotations

import time

from typing import TYPE_CHECKING

import numpy as np

from solvers.pmp.bounds import EPS
from solvers.pmp.functions import Functions, Theta

if TYPE_CHECKING:
    from solvers.pmp import PMPOptions

ARMIJO = 1e-4
STEP_TOL = 1e-12  # Newton stops when its step is this small relative to max(1, ‖U‖∞)
MIN_STEP = 1e-14  # the line search gives up below this step


def newton_homotopy(fun: Functions, U: np.ndarray, theta: Theta, o: "PMPOptions", cold: bool) -> tuple:
    """Newton at decreasing barrier levels γ_0 > … > γ from a cold start, at γ alone otherwise."""
    levels = [o.gamma]
    if cold:
        while levels[-1] < o.gamma_init * (1 - 1e-9):
            levels.append(levels[-1] / o.gamma_factor)
        levels = levels[::-1]
    total = 0
    for level in levels:
        U, status, iters, ok = newton(fun, U, theta, o, level)
        total += iters
        if not ok:
            return U, status, total, False
    return U, "converged", total, True


def newton(fun: Functions, U: np.ndarray, theta: Theta, o: "PMPOptions", gamma: float) -> tuple:
    """Damped Newton on H_ω(U) = 0 with the barrier weight ``gamma``: (U, status, iterations, success)."""
    F, Jac, Phi = fun.newton(U, theta, gamma)
    scale = max(1.0, float(np.max(np.abs(fun.gradient(U, theta)))))
    tol = o.tol * scale * gamma / o.gamma
    for it in range(o.max_iter + 1):
        if not (np.all(np.isfinite(F)) and np.all(np.isfinite(Jac)) and np.isfinite(Phi)):
            return U, "non-finite evaluation", it, False
        if np.all(np.abs(F) <= tol + fun.rounding(U, gamma)):
            return U, "converged", it, True
        if it == o.max_iter:
            break
        if time.perf_counter() > theta.deadline:
            return U, "timeout", it, False
        d = descent_direction(Jac, F.ravel(order="F")).reshape(U.shape, order="F")
        slope = float(F.ravel(order="F") @ d.ravel(order="F"))
        # Near an active bound H_ω cannot be computed better than ~λ²·eps·|u|/γ (the gap
        # u − lb ≈ γ/λ loses digits): the iteration also ends when the Newton step is
        # negligible or the decrease it predicts is below the precision of Φ.
        if (np.max(np.abs(d)) <= STEP_TOL * max(1.0, float(np.max(np.abs(U))))
                or -slope <= 1e3 * EPS * max(1.0, abs(Phi))):
            return U, "converged", it, True
        step, trial, Phi_t = _backtrack(fun, U, d, theta, gamma, Phi, slope)
        if step < MIN_STEP or Phi - Phi_t <= 10 * EPS * max(1.0, abs(Phi)):
            # Φ cannot decrease any further in floating point: accept if stationary enough.
            ok = bool(np.all(np.abs(F) <= 1e3 * (tol + fun.rounding(U, gamma))))
            return U, "converged" if ok else "line search failed", it, ok
        U = trial
        F, Jac, Phi = fun.newton(U, theta, gamma)
    return U, "maximum iterations", o.max_iter, False


def _backtrack(fun: Functions, U: np.ndarray, d: np.ndarray, theta: Theta, gamma: float, Phi: float,
               slope: float) -> tuple[float, np.ndarray, float]:
    """Armijo backtracking on Φ from the fraction-to-boundary step: (step, trial U, Φ there).

    Below MIN_STEP it stops with the step below it and the last trial evaluated (at twice that step).
    """
    step = fun.max_step(U, d)
    while True:
        trial = U + step * d
        _, Phi_t = fun.merit(trial, theta, gamma)
        if np.isfinite(Phi_t) and Phi_t <= Phi + ARMIJO * step * slope:
            return step, trial, Phi_t
        step *= 0.5
        if step < MIN_STEP:
            return step, trial, Phi_t


def descent_direction(Jac: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Solve (Jac + σD) d = −F, D = |diag Jac|, σ ≥ 0 the smallest shift (×10 from 1e-10) that makes it positive definite.

    The Jacobian is equilibrated first, S = D^{-1/2} Jac D^{-1/2} (unit diagonal), and the shift is σI on S:
    each variable's own curvature times σ. A shift relative to the largest diagonal entry instead (the
    barrier's γ/gap² at a nearly active bound, 1e9-1e12) swamped the model's curvature (1e-3-1) in the free
    directions by 10-1e4: Newton degenerated to a scaled steepest descent and stalled at the iteration limit
    0.03-50 % above the solution (measured on the off-path cold starts, the figure-eight and the waypoints).
    """
    Jac = 0.5 * (Jac + Jac.T)  # the Hessian of Φ, symmetric up to rounding
    diag = np.abs(np.diag(Jac))
    diag = np.maximum(diag, 1e-12 * max(1.0, float(np.max(diag))))
    s = 1.0 / np.sqrt(diag)
    S = Jac * s[:, None] * s[None, :]
    eye = np.eye(len(F))
    shift = 0.0
    while True:
        try:
            L = np.linalg.cholesky(S + shift * eye)
            break
        except np.linalg.LinAlgError:
            shift = 1e-10 if shift == 0.0 else 10.0 * shift
    return -s * np.linalg.solve(L.T, np.linalg.solve(L, s * F))
