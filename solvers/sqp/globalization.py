"""Globalisation of the SQP: the filter line search, or a non-monotone ℓ1-merit line search.

The filter line search of Wächter and Biegler (2006), with one second-order correction (of the dynamics
defects and, where linearised, of the objective bounds) when the full step is rejected, and the step of the QP with a
proximal term where backtracking finds nothing above PROXIMAL_ALPHA (infeasible subproblems go to the elastic QP
instead of a restoration phase); φ = s_f f is IPOPT's scaled
objective, θ = ‖g‖₁ + Σ s_b max(0, J_j − δ_j) the constraint violation. The option
"l1-merit" backtracks on f + μ θ against the worst of the last MEMORY accepted iterates.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from solvers.sqp.model import Evaluation, SolveData
from solvers.sqp.qp import QPSolution

ARMIJO = 1e-4
TINY_STEP = 1e-11  # relative to the iterate: below it, a step is taken without line search
MEMORY = 4  # ℓ1 merit: non-monotone reference, the worst merit of the last MEMORY accepted iterates
GAMMA_THETA, GAMMA_PHI, S_THETA, S_PHI = 1e-5, 1e-5, 1.1, 2.3  # the filter's constants, as in IPOPT
# The filter's envelope θ ≤ THETA_MAX·max(1, θ_0). IPOPT's factor 1e4 assumes scaled constraints; here θ is
# the ℓ1 sum of raw dynamics defects of O(1) states, and from a rolled-out cold start (θ_0 ≈ 0) 1e4 let the
# first full step through to yaw rates of 10-14 rad/s (the linearisation at r = 0 has no quadratic damping),
# where RK4 at dt = 0.1 is unstable (∂r_{k+1}/∂r_k ~ 1e3): the next QP's feasible points are ~1e11 and both
# QP solvers report it primal infeasible (measured on 17 of 34 off-path cold starts; HiGHS finds it feasible).
THETA_MAX = 10.0
BOUND_EXCESS = 1.0  # see Filter.search
BACKTRACKS = 40
PROXIMAL_ALPHA = 1e-4  # a step length below which the line search turns to the proximal QP's step (Filter.search)
EPS = float(np.finfo(float).eps)


def trial(data: SolveData, w: np.ndarray, d: np.ndarray, alpha: float, s_b) -> tuple:
    """(f, θ, g, J) at w + αd: objective, violation ‖g‖₁ + Σ s_b max(0, J_j − δ_j), defects, objectives."""
    # The point the step would take: inside the (linear) bounds, as Iteration._take_step keeps it, so that
    # a step beyond a bound (the elastic QP's, or a QP's rounding) is judged by the defects it leaves.
    J, g = data.model.trial(w, d, alpha, data.x0, data.P)
    return float(data.c @ J), violation(J, g, data.bounded, data.delta, s_b), g, J


def violation(J, g, bounded, delta, s_b) -> float:
    if not len(bounded):
        return float(np.abs(g).sum())  # + 0.0: the same value
    return float(np.abs(g).sum() + (s_b * np.maximum(J[list(bounded)] - delta, 0.0)).sum())


class Filter:
    """The filter line search of Wächter and Biegler (2006), without restoration phase.

    φ = s_f f (IPOPT's scaled objective), θ the constraint violation. A step is taken on the
    Armijo condition for φ when the iterate is nearly feasible and the step is a descent
    direction that dominates θ (switching condition); otherwise it must reduce θ or φ by a
    margin and not be dominated by the filter, which then grows.
    """

    def __init__(self) -> None:
        self.entries: list[tuple[float, float]] = []
        self.theta_max = self.theta_min = None

    def search(self, data: SolveData, w: np.ndarray, sol: QPSolution, ev: Evaluation, q: np.ndarray, scale: tuple,
               nu: np.ndarray, correction: Callable[[np.ndarray, np.ndarray], QPSolution | None] | None = None,
               proximal: Callable[[], QPSolution | None] | None = None) -> tuple:
        """(α, QP solution, J at the new iterate) of an acceptable step, or (None, sol, None); one second-order
        correction if α = 1 fails, and once α would fall below PROXIMAL_ALPHA, the search again from α = 1 along
        ``proximal()``'s step where it gives one (the QP with a proximal term: loop.Iteration._proximal).
        ``nu``: the iterate's objective-bound multipliers."""
        s_f, s_b = scale
        bounded, delta = data.bounded, data.delta
        b = list(bounded)
        phi, theta = s_f * float(data.c @ ev.J), violation(ev.J, ev.g, bounded, delta, s_b)
        if self.theta_max is None:
            self.theta_max, self.theta_min = THETA_MAX * max(1.0, theta), 1e-4 * max(1.0, theta)
        # Comparisons allow for rounding in φ (IPOPT's relative 10 ε_mach), or steps near the
        # solution, whose predicted decrease is below rounding, would never pass. An active objective
        # bound adds its own: the step that restores J_j's rounding error (~ε max(1, |δ_j|)) moves f by
        # ν_j times that. Measured at an active J_1 ≤ δ with ν ~ 8e4 (sqp-clarabel, LO stage 2's end
        # game): θ at 1e-15, slopes of +5e-13 … +1.6e-12 against a tolerance of 4.7e-13, every full step
        # refused and the filter's entries at θ ~ 1e-15 then cutting steps to α ~ 1e-6, the KKT residual
        # stuck at 7e-6 … 2.5e-4 until max_iter (paper-lo steps 76 and 176 of 200, authors-lo and line-lo).
        # ν_j is the smaller of the iterate's and the QP's: a nearly degenerate or an elastic QP's (~1e11) is
        # not taken (loop.MULTIPLIER_LIMIT), and would let φ rise by ~1e-2.
        bound_rounding = 0.0
        if b:
            bound_rounding = s_f * float(np.sum(np.minimum(np.abs(sol.nu), nu) * np.maximum(1.0, np.abs(delta))))
        tol_phi = 10 * EPS * (max(1.0, abs(phi)) + bound_rounding)

        # The objective bounds are held near: a trial may not exceed δ_j by more than max(1, |δ_j|)
        # (or the start's excess). Starting at the J_1-optimum of LO stage 1, where ∇J_1 ≈ 0, the
        # linearised bound says nothing, and the filter alone lets J_1 run far above δ.
        if b:
            cap = np.maximum(BOUND_EXCESS * np.maximum(1.0, np.abs(delta)), ev.J[b] - delta)

        def within_bound(J_t: np.ndarray) -> bool:
            return not b or bool((J_t[b] - delta <= cap).all())

        def acceptable(alpha: float, slope: float, f_t: float, theta_t: float) -> bool:
            return self._acceptable(phi, theta, tol_phi, alpha, slope, s_f * f_t, theta_t)

        d = sol.d
        slope = s_f * float(q @ d)
        alpha = 1.0
        for i in range(BACKTRACKS):
            f_t, theta_t, g_t, J_t = trial(data, w, d, alpha, s_b)
            if within_bound(J_t) and acceptable(alpha, slope, f_t, theta_t):
                return alpha, sol, J_t
            if i == 0 and correction is not None and np.isfinite(theta_t):
                # the linearisation's errors at w + d: the defects, and J_j − (J_j + ∇J_jᵀd) on the bounds
                soc = correction(g_t, J_t[b] - ev.J[b] - ev.G[b] @ d)
                if soc is not None:
                    f_c, theta_c, _, J_c = trial(data, w, soc.d, 1.0, s_b)
                    if within_bound(J_c) and acceptable(1.0, slope, f_c, theta_c):
                        return 1.0, soc, J_c
            if proximal is not None and alpha * 0.5 < PROXIMAL_ALPHA:
                alt, proximal = proximal(), None
                if alt is not None:
                    sol, d = alt, alt.d
                    slope = s_f * float(q @ d)
                    alpha = 1.0
                    continue
            alpha *= 0.5
        return None, sol, None

    def _acceptable(self, phi: float, theta: float, tol_phi: float, alpha: float, slope: float, phi_t: float,
                    theta_t: float) -> bool:
        """Whether the trial (φ_t, θ_t) at step α is accepted from (φ, θ); an accepted θ-step grows the filter."""
        if not (np.isfinite(phi_t) and np.isfinite(theta_t) and theta_t <= self.theta_max):
            return False
        if any(theta_t >= th and phi_t >= ph + tol_phi for th, ph in self.entries):
            return False
        switching = slope < 0 and alpha * (-slope) ** S_PHI > theta**S_THETA
        if theta <= self.theta_min and switching:
            return phi_t <= phi + ARMIJO * alpha * slope + tol_phi
        if theta_t <= (1 - GAMMA_THETA) * theta or phi_t <= phi - GAMMA_PHI * theta + tol_phi:
            self.entries.append(((1 - GAMMA_THETA) * theta, phi - GAMMA_PHI * theta))
            return True
        return False


def l1_line_search(data: SolveData, w: np.ndarray, d: np.ndarray, ev: Evaluation, q: np.ndarray, mu: float,
                   history: list) -> tuple:
    """Backtracking on φ = f + μ (‖g‖₁ + Σ max(0, J_j − δ_j)); returns (α, history, J at the new iterate) or
    (None, history, None)."""
    ones = np.ones(len(data.bounded))
    f0, v0 = float(data.c @ ev.J), violation(ev.J, ev.g, data.bounded, data.delta, ones)
    history = (history + [(f0, v0)])[-MEMORY:]
    ref = max(f + mu * v for f, v in history)
    slope = float(q @ d) - mu * v0
    alpha = 1.0
    for _ in range(BACKTRACKS):
        f, v, _, J = trial(data, w, d, alpha, ones)
        phi = f + mu * v
        if np.isfinite(phi) and phi <= ref + ARMIJO * alpha * min(slope, 0.0):
            return alpha, history, J
        alpha *= 0.5
    return None, history, None
