"""Theorem 1 (WS/LO dual-weight equivalence), checked at one state.

Solve LO stage 1 (18a) for J1*, stage 2 (22) with δ = J1* + ε, take ν, set α = ν/(1+ν)
(ᾱ = α/(1−α) = ν, NOTES.md item 10). Then (a) the WS KKT residual at the LO point,
computed from the problem; (b) WS warm-started at the LO point; (c) WS from a cold start.
"""

from __future__ import annotations

import numpy as np

from bench.kkt import kkt_report
from problems.mompc import MOMPCProblem
from problems.ocp import Guess, Scalarization
from solvers import Solver

# A cold-start WS solution counts as "the same point" below this relative distance in U.
SAME_POINT_RTOL = 1e-6
# J1 above δ by more than this (relative) counts as violating the LO constraint.
VIOLATION_RTOL = 1e-6


def theorem1_case(problem: MOMPCProblem, solver: Solver, epsilon: float, xi: np.ndarray | None = None) -> dict:
    """One Theorem 1 case with absolute ε at state ξ (the scenario's initial state by default)."""
    ocp = problem.ocp
    xi = problem.initial_xi() if xi is None else xi
    z0 = problem.augment(xi, 0.0)
    P = problem.stage_parameters(xi[6])
    cold = problem.cold_start(z0, P)

    r1 = solver.solve(ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    delta = float(r1.J[0]) + epsilon
    lo = Scalarization((0.0, 1.0), ((0, delta),))
    r2 = solver.solve(ocp, z0, P, lo, Guess(r1.Z, r1.U))
    nu = float(r2.nu[0])
    alpha = nu / (1.0 + nu)
    ws = Scalarization((alpha, 1.0 - alpha))
    kkt_lo = kkt_report(ocp, z0, P, lo, r2.U, r2.nu)
    kkt_ws = kkt_report(ocp, z0, P, ws, r2.U)

    # WS multipliers are the LO ones scaled by (1 − α): J_W = (1 − α)(ᾱ J1 + J2).
    s = 1.0 - alpha
    warm = solver.solve(ocp, z0, P, ws, Guess(r2.Z, r2.U, s * r2.lam_dyn, s * r2.lam_u, s * r2.lam_z))
    cold_ws = solver.solve(ocp, z0, P, ws, cold)

    def gaps(r) -> dict:
        rel = float(np.linalg.norm(r.U - r2.U) / np.linalg.norm(r2.U))
        return {
            "status": r.status, "success": r.success, "iterations": r.iterations,
            "rel_dU": rel, "dJ1": float(abs(r.J[0] - r2.J[0])), "dJ2": float(abs(r.J[1] - r2.J[1])),
            "same_point": rel <= SAME_POINT_RTOL,
            "violates_J1_bound": bool(r.J[0] > delta + VIOLATION_RTOL * max(1.0, abs(delta))),
            "ws_objective": float(r.objective), "ws_objective_at_lo": float(np.dot(ws.weights, r2.J)),
        }

    return {
        "epsilon": epsilon, "J1_star": float(r1.J[0]), "delta": delta,
        "lo_status": [r1.status, r2.status], "lo_success": bool(r1.success and r2.success),
        "J1": float(r2.J[0]), "J2": float(r2.J[1]), "nu": nu, "alpha": alpha,
        "active": bool(nu > 0 and abs(r2.J[0] - delta) <= 1e-6 * max(1.0, abs(delta))),
        "kkt_lo": kkt_lo.worst, "kkt_ws_at_lo": kkt_ws.worst,
        "warm": gaps(warm), "cold": gaps(cold_ws),
    }
