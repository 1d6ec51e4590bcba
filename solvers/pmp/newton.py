"""Newton on the stationarity conditions H_ω(U) = 0 (17e), with the barrier homotopy.

The Newton step by the Riccati recursion over the stages (solvers.pmp.riccati: the exact
Hessian of Φ in O(N), shifted or the Gauss-Newton one where that is not positive definite), then an
Armijo backtracking line search on Φ along the feedback rollout U(α) (Functions.trial:
u_k = ū_k + α k̃_k + K_k (z_k(α) − z̄_k), tangent d at α = 0), from the fraction-to-boundary
step of d (U stays strictly inside the bounds; a trial outside them is shortened). Along
U + αd instead, single shooting over a long horizon (N = 80 and beyond from a cold start)
accepted 1-3 % of each step and ended at the iteration limit: the states' deviation from
the linearised response grows along the horizon, which the feedback removes. From a cold
start the barrier weight decreases geometrically, ``gamma_init``, ``gamma_init``·``gamma_factor``,
… down to γ; a warm start solves at γ directly. Converged: |H_ω| ≤ ``tol``·max(1, ‖∇f‖∞)
(scaled with the level) plus the barrier term's rounding error, or a Newton step below
STEP_TOL relative, or a predicted decrease of Φ below 1e3·eps times Φ's magnitude (_magnitude).

State bounds (solvers.pmp.states): a trial whose rollout leaves their interior is rejected by the
line search (Functions.merit), which backtracks. A start whose rollout is not strictly inside is
solved with the state barrier relaxed (δ = RELAX); the first accepted iterate at which the relaxation
is inactive drops it (the relaxed and exact Φ coincide there), and a solve only converges exact: at
a relaxed solution δ is dropped if it is strictly inside, else divided by 10, and below MIN_RELAX the
solve fails ("states outside their bounds").

State equalities with theta.kkt (warm starts, barrier exact: Functions.kkt_active): the step is the
KKT step in (U, μ) (Functions.kkt_step); μ takes the primal step's share of Δμ, converged needs ‖g‖∞ ≤ ``al_tol``
too, and a step whose change of Φ is below Φ's precision is still taken in full where it reduces ‖g‖∞. Where the
fraction-to-boundary rule shortens such a step, the line search first tries the projected path, each input kept
within the rule's share of its gaps (_backtrack).
"""

from __future__ import annotations

import time

from typing import TYPE_CHECKING

import numpy as np

from solvers.pmp.bounds import EPS
from solvers.pmp.functions import Functions, Theta
from solvers.pmp.states import RELAX

if TYPE_CHECKING:
    from solvers.pmp import PMPOptions

ARMIJO = 1e-4
STEP_TOL = 1e-12  # Newton stops when its step is this small relative to max(1, ‖U‖∞)
MIN_STEP = 1e-14  # the line search gives up below this step
MIN_RELAX = 1e-12  # a start outside the state bounds fails when it needs a relaxation below this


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


def newton(fun: Functions, U: np.ndarray, theta: Theta, o: "PMPOptions", gamma: float,
           max_iter: int | None = None) -> tuple:
    """Damped Newton on H_ω(U) = 0 with the barrier weight ``gamma``: (U, status, iterations, success).

    ``max_iter``: the iteration limit instead of the option's (C/GMRES's corrections, solvers.pmp.solver).
    """
    theta.relax = 0.0
    F, Phi, Z, Lam, J = fun.residual(U, theta, gamma)
    if not fun.states.inside(Z):  # a start outside the state bounds: relaxed until an iterate is inside
        theta.relax = RELAX
        F, Phi, Z, Lam, J = fun.residual(U, theta, gamma)
    scale = max(1.0, float(np.max(np.abs(fun.gradient(U, theta)))))
    tol = o.tol * scale * gamma / o.gamma
    max_iter = o.max_iter if max_iter is None else max_iter
    for it in range(max_iter + 1):
        if not (np.all(np.isfinite(F)) and np.isfinite(Phi) and np.all(np.isfinite(Z)) and np.all(np.isfinite(Lam))):
            return U, "non-finite evaluation", it, False
        # with state equalities, exact (not relaxed): the KKT step's, stationary and feasible
        kkt = fun.kkt_active(theta)
        violation = fun.states.violation(Z) if kkt else 0.0
        feasible = violation <= o.al_tol
        if np.all(np.abs(F) <= tol + fun.rounding(U, gamma)) and feasible:
            if theta.relax == 0 or not _tighten(fun, Z, theta):
                return _solved(U, theta, it)
            F, Phi, Z, Lam, J = fun.residual(U, theta, gamma)
            continue
        if it == max_iter:
            break
        if time.perf_counter() > theta.deadline:
            return U, "timeout", it, False
        d, _, feedback, step_mu = fun.kkt_step(U, theta, gamma, F, Z, Lam, J)
        if not np.all(np.isfinite(d)):
            return U, "non-finite evaluation", it, False
        mu, nu = theta.mu, theta.nu
        if step_mu is not None:  # state equalities: the KKT step's multipliers, Φ and H_ω at them (linear in μ, ν)
            theta.mu, theta.nu = mu + step_mu[0], nu + step_mu[3]
            F, Phi = F + step_mu[1], Phi + step_mu[2]
        slope = float(np.sum(F * d))
        # Near an active bound H_ω cannot be computed better than ~λ²·eps·|u|/γ (the gap
        # u − lb ≈ γ/λ loses digits): the iteration also ends when the Newton step is
        # negligible or the decrease it predicts is below the precision of Φ.
        negligible = np.max(np.abs(d)) <= STEP_TOL * max(1.0, float(np.max(np.abs(U))))
        magnitude = _magnitude(fun, theta, Phi, Z)
        if negligible or -slope <= 1e3 * EPS * magnitude:
            if kkt and not negligible and violation > o.al_tol:
                # The state equalities still off, by a step whose change of Φ is below Φ's precision: the KKT
                # step is a Newton step on g = 0 there, taken in full (to the bounds) where it reduces ‖g‖∞.
                trial = fun.trial(U, theta, feedback, fun.max_step(U, d))
                evaluated = fun.merit(trial, theta, gamma)
                if np.isfinite(evaluated[1]) and fun.states.violation(evaluated[2]) < violation:
                    U = trial
                    F, Phi, Z, Lam, J = evaluated
                    continue
            if theta.relax == 0 or not _tighten(fun, Z, theta):
                return _solved(U, theta, it)
            F, Phi, Z, Lam, J = fun.residual(U, theta, gamma)
            continue
        step, trial, evaluated = _backtrack(fun, U, d, feedback, theta, gamma, Phi, slope, F if kkt else None)
        if step < MIN_STEP or Phi - evaluated[1] <= 10 * EPS * magnitude:
            # Φ cannot decrease any further in floating point: accept if stationary enough.
            ok = bool(np.all(np.abs(F) <= 1e3 * (tol + fun.rounding(U, gamma)))) and theta.relax == 0
            return U, "converged" if ok else "line search failed", it, ok
        U = trial
        F, Phi, Z, Lam, J = evaluated
        if step_mu is not None and step < 1:
            # The multipliers take the primal step's share of theirs (as IPOPT's equality multipliers do): a full
            # Δμ with a short primal step cycled on authors-lo-section5's relaxed cold start (‖H_ω‖∞ 0.1 ↔ 0.3).
            theta.mu, theta.nu = mu + step * step_mu[0], nu + step * step_mu[3]
            F, Phi, Z, Lam, J = fun.residual(U, theta, gamma)
        if theta.relax > 0 and fun.states.inside(Z, theta.relax):  # the relaxation inactive: exact from here on
            theta.relax = 0.0
            F, Phi, Z, Lam, J = fun.residual(U, theta, gamma)
    return U, "maximum iterations", max_iter, False


def _magnitude(fun: Functions, theta: Theta, Phi: float, Z: np.ndarray) -> float:
    """The scale of Φ's rounding error: max(1, |Φ|), plus Σ|μ|·max(1, |z|) over the state equalities.

    The term μᵀg (g = z − z̄) carries the rounding of z times μ, which is not small beside Φ where the
    multipliers are large: with LO stage 2's degenerate bound (J1 ≤ J1* + ε, ε ~ 1e-5, beside ξ̃_N = 0) μ reaches
    2e6 and Φ ~ 1e3 varies by ~1e-9 between evaluations of the same point, which a bound of eps·|Φ| ~ 2e-13 mistook
    for a decrease still to be made (the line search failed at ‖g‖∞ = 5e-11, |J1 − δ| = 7e-11).
    """
    scale = max(1.0, abs(Phi))
    if fun.states.equalities:
        scale += float(np.sum(np.abs(theta.mu) * np.maximum(1.0, np.abs(Z[:, 1:]))))
    return scale


_OUTSIDE = f"states outside their bounds (relaxed barrier down to {MIN_RELAX:g})"


def _solved(U: np.ndarray, theta: Theta, it: int) -> tuple:
    """The outcome at a solution of the barrier problem: converged where it is exact, else (the relaxation could
    not be tightened further, _tighten) outside the state bounds."""
    return (U, "converged", it, True) if theta.relax == 0 else (U, _OUTSIDE, it, False)


def _tighten(fun: Functions, Z: np.ndarray, theta: Theta) -> bool:
    """At a solution of the relaxed barrier: exact if its rollout is strictly inside, else δ/10 (False below MIN_RELAX)."""
    theta.relax = 0.0 if fun.states.inside(Z) else 0.1 * theta.relax
    return theta.relax == 0 or theta.relax >= MIN_RELAX


def _backtrack(fun: Functions, U: np.ndarray, d: np.ndarray, feedback: tuple, theta: Theta, gamma: float,
               Phi: float, slope: float, F: np.ndarray | None = None) -> tuple[float, np.ndarray, tuple]:
    """Armijo backtracking on Φ from the fraction-to-boundary step: (step, trial U, residual there).

    With ``F`` (H_ω at U: the KKT steps beside state equalities), where the fraction-to-boundary rule shortens the
    step, first along the projected path U(α) with each input kept within that rule's share of its gaps
    (InputBounds.projection_box), α = 1, 1/2, … above the rule's step, with Armijo's condition on the first-order
    change H_ωᵀ(U(α) − U): a few inputs that would cross their bounds stop short of them, the others take their
    step (a projected Newton search, Bertsekas 1982). Without it, at paper-lo-terminal's step-3 warm start (z_N 0.82
    off the set) the KKT steps asked for |d| of 2e3 … 2e4 against forces bounded by 500 (free inputs of a nearly flat
    cost), the rule cut every component to 1e-3 … 1e-1 of its step and ‖g‖∞ fell from 0.82 to 8e-3 in the 100
    iterations (converged after 165); along the projected path to 0.10 in the first step (converged after 35).
    Below MIN_STEP it stops with the step below it and the last trial evaluated (at twice that step).
    """
    step = fun.max_step(U, d)
    alpha = 1.0
    box = fun.projection_box(U) if F is not None and step < 1.0 else None
    while box is not None and alpha > step:
        trial = fun.trial(U, theta, feedback, alpha, box)
        evaluated = fun.merit(trial, theta, gamma)
        change = float(np.sum(F * (trial - U)))
        if np.isfinite(evaluated[1]) and change < 0 and evaluated[1] <= Phi + ARMIJO * change:
            return alpha, trial, evaluated
        alpha *= 0.5
    while True:
        trial = fun.trial(U, theta, feedback, step)
        evaluated = fun.merit(trial, theta, gamma)
        Phi_t = evaluated[1]
        if np.isfinite(Phi_t) and Phi_t <= Phi + ARMIJO * step * slope:
            return step, trial, evaluated
        step *= 0.5
        if step < MIN_STEP:
            return step, trial, evaluated
