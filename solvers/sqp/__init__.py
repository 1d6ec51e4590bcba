"""SQP on the multiple-shooting OCP: exact or Gauss-Newton Hessian, filter line search, RTI.

Variables w = (z_0, u_0, …, z_N) as in the IPOPT backend; constraints z_0 = x̂, z_{k+1} = F(z_k, u_k),
the input/state bounds and, for LO stage 2 (18b) with (20), J_j ≤ δ_j. Each iteration solves the
subproblem of solvers/sqp/qp with

* the exact Hessian of L = Σ c_i J_i + Σ ν_j (J_j − δ_j) + λᵀ g, made convex without changing the
  QP on its feasible set when the reduced Hessian is positive definite (the Riccati-based,
  sparsity-preserving convexification of convexify.riccati_convexify), with curvature on the bounds
  active at w that leaves the QP's solution unchanged while they stay active (at bang-bang
  solutions the full-space reduced Hessian is indefinite although the problem's, on the free
  directions, is not); where it is still not convex, IPOPT's inertia correction H + δI (smallest δ)
  and then the recursion's projection of M_uu,k; stage blocks mirrored (|eigenvalue|) or clipped
  only to retry a QP that failed numerically;
  or the Gauss-Newton matrix Σ (c_i + ν_i) 2 J_rᵀ W J_r ("gauss-newton", the RTI default);
* J_j ≤ δ_j either as the second-order cone ‖W^{1/2}(r + J_r d)‖² ≤ δ (the Gauss-Newton model of
  J_j; with Clarabel) or linearised, J_j + ∇J_jᵀ d ≤ δ (PIQP, OSQP; and with the exact Hessian
  after the cone phase, once the KKT residual is below cone_switch, for fast local convergence, or once
  a cone QP fails or has no feasible point).

Globalisation: the filter line search of Wächter and Biegler (2006) with one second-order correction
(option: a non-monotone ℓ1-merit line search). A subproblem without a feasible point (a terminal set out
of the linearised reach, a linearised J_j ≤ δ_j the model cannot meet, or one the QP solver could not
solve) is replaced by its elastic form (Sℓ1QP, solvers/sqp/qp/elastic.py: ℓ1-penalised slacks on the
dynamics rows and the objective bounds) until its slacks vanish; an elastic step moves the iterate only
(its multipliers are the penalty's), as does a step whose multipliers exceed loop.MULTIPLIER_LIMIT times
the elastic penalty (a nearly degenerate linearisation); a linearised objective bound that the QP found
inactive but that binds after the step through its curvature keeps its multiplier (loop.BOUND_HOLD: LO
stage 2 starts at the J_1-optimum, where ∇J_1 ≈ 0); after a failed line search the QP's multipliers
rebuild the subproblem once at the same iterate, and each solve sets its QP solvers up afresh.
Termination on the KKT residual, scaled like IPOPT's (tol, default 1e-8). Mode "rti": one Gauss-Newton QP
from the guess (the shifted previous solution), full step (the elastic QP's where the QP has no feasible
point); a step that leaves dynamics defects above loop.RTI_MAX_DEFECT keeps its inputs and takes its
states from their rollout (stat ``rti_rollouts``), which stops RTI's divergence from starts far off the
path.

The subproblem is solved as it is (sparse) or condensed onto the input steps (qp_form; dense, N·nu
variables, solvers/sqp/qp/condensed.py; the condensing and the expansion of its solution are two compiled
CasADi functions, solvers/sqp/qp/condensing.py), which pays at short horizons. The condensed QP's
Hessian is the reduced Hessian itself: where it is positive definite (and no terminal set is in the QP) the
exact blocks go in as they are, without the convexification (loop.Iteration._solve_reduced).

Modules: model (the CasADi model and its evaluation: one compiled call per iterate gives the derivatives,
the KKT residual's terms and the active bounds), convexify (the QP's Hessian blocks; riccati: its
recursion as one compiled call), globalization (line searches, trial points: one compiled call each),
kkt (the termination residual), loop (one solve's iteration), solver (the backend object), qp (the
subproblem and its solvers). With ``jit`` every compiled function is C (solvers/compiled.py).
This module holds the backend records.
"""

from __future__ import annotations

from dataclasses import dataclass

from problems.validate import choice, flag, integer, number, tolerance
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, Stat, Variant, register
from solvers.sqp.solver import SQPSolver

__all__ = ["RTI", "STATS", "SQPOptions", "SQPSolver"]


@dataclass(frozen=True)
class SQPOptions(Options):
    mode: str = option("converged", lambda k, v: choice(k, v, ("converged", "rti")),
                       "converged SQP, or one Gauss-Newton QP per step (real-time iteration)")
    tol: float = option(1e-8, tolerance, "KKT residual, scaled as IPOPT's")
    max_iter: int = option(100, lambda k, v: integer(k, v, 1, 100_000), "iteration limit")
    acceptable_tol: float = option(1e-6, tolerance, "as IPOPT's: acceptable_iter iterates below it end as success")
    acceptable_iter: int = option(15, lambda k, v: integer(k, v, 0, 100_000), "see acceptable_tol")
    hessian: str = option("auto", lambda k, v: choice(k, v, ("auto", "exact", "gauss-newton")),
                          "auto: exact, Gauss-Newton in rti")
    convexify: str = option("mirror", lambda k, v: choice(k, v, ("mirror", "clip")), "block fallback")
    globalization: str = option("filter", lambda k, v: choice(k, v, ("filter", "l1-merit")), "line search")
    min_eig: float = option(1e-8, lambda k, v: number(k, v, positive=True), "floor of the convexified eigenvalues")
    objective_bound: str = option("auto", lambda k, v: choice(k, v, ("auto", "cone", "linear")),
                                  "J_j ≤ δ_j as a cone (auto: where the QP solver has one) or linearised")
    cone_switch: float = option(1e-3, lambda k, v: number(k, v, nonneg=True),
                                "KKT residual below which the linearised bound replaces the cone")
    qp_tol: float = option(0.0, lambda k, v: number(k, v, nonneg=True), "0: tol/10 within [1e-10, 1e-9]")
    jit: bool = option(False, flag, "compile the model's functions, the Riccati recursion and the condensing to C "
                                    "(cached on disk; CasADi's virtual machine otherwise): paper-ws about 2x faster "
                                    "per step at N = 10, 1.2-1.8x at N = 40 and 80; the first closed loop compiles "
                                    "for about 16 s at N = 10, 65 s at N = 40, 250 s at N = 80")
    proximal: float = option(1e-8, lambda k, v: number(k, v, nonneg=True),
                             "σ relative to max|diag H|: where the line search finds no step above 1e-4, the QP again "
                             "with σ on its Hessian's diagonal, once per iteration (0: never)")
    qp_max_iter: int = option(200, lambda k, v: integer(k, v, 1, 100_000), "QP iteration limit")
    qp_form: str = option("auto", lambda k, v: choice(k, v, ("auto", "sparse", "condensed")),
                          "the QP as it is (sparse) or in the input steps alone (condensed: dense, N·nu "
                          "variables; Clarabel and PIQP); auto: condensed up to N = 12 (measured crossover: "
                          "solvers/sqp/solver.py, CONDENSE_MAX_N)")


STATS = {
    "qp_s": Stat("s", "time in the QPs: the QP solver, and in the condensed form the condensing, the reduced "
                      "Hessian's positive-definiteness test and the expansion of the solution"),
    "qp_solver_s": Stat("s", "time inside the QP solver's own calls (its setup or update, and its solve; cvxpy "
                             "routes: the solve times the solver reports to cvxpy, NaN where it reports none): "
                             "solve_time_s minus it is the SQP's own time"),
    "eval_s": Stat("s", "time evaluating functions and derivatives (line search included; the KKT residual's terms "
                        "and the active-bound test come from the same compiled call)"),
    "convexify_s": Stat("s", "time making the Hessian blocks convex"),
    "overhead_s": Stat("s", "the rest of the solve: Python between the calls"),
    "kkt": Stat("-", "KKT residual at the returned iterate, scaled as IPOPT's (RTI: at the point its step "
                       "linearised at, the shifted plan)"),
    "build_s": Stat("s", "time building functions and QP patterns (first solve of a problem only)"),
    "convexified_stages": Stat("-", "iterations whose Hessian needed a change to be convex"),
    "elastic_qps": Stat("-", "subproblems solved in their elastic form (no feasible point, or the QP solver failed)"),
    "proximal_qps": Stat("-", "QPs solved again with a proximal term after the line search found no step above "
                              "1e-4 (option proximal)"),
    "rti_rollouts": Stat("-", "RTI: 1 where the step's dynamics defects exceeded loop.RTI_MAX_DEFECT and its "
                              "states were replaced by the rollout of its inputs"),
}
RTI = Variant("rti", {"mode": "rti"}, closed_loop_only=True,
              approximate="one Gauss-Newton QP per step from the shifted plan: not a converged solve")
_SQP_CAPABILITIES = Capabilities(objective_bounds=True, state_bounds=True, multipliers=True, rti=True)

for _qp, _method, _extra in (
    ("clarabel", "SQP, exact Hessian convexified, filter line search; QPs by Clarabel's native API", {}),
    ("piqp", "SQP, exact Hessian convexified, filter line search; QPs by PIQP's native sparse API", {}),
    ("cvxpy-clarabel", "the same SQP, QPs through cvxpy (DPP, built once) to Clarabel", {}),
    ("cvxpy-piqp", "the same SQP, QPs through cvxpy (DPP, built once) to PIQP", {}),
    ("cvxpy-osqp", "the same SQP, QPs through cvxpy to OSQP (ADMM)",
     {"agreement_tol": 1e-4, "default": False, "requires": ("osqp",),
      "not_default": "OSQP fails the SQP subproblems at its iteration limit (measured: 20 of 20 steps, ~1 s each)"}),
):
    register(Backend(
        name=f"sqp-{_qp}", method=_method, options=SQPOptions,
        factory=lambda name, options, qp=_qp: SQPSolver(name, options, qp),
        capabilities=_SQP_CAPABILITIES, stats=STATS,
        # The RTI variant is compared for the native QP interfaces; through cvxpy it would add only
        # the modelling layer's overhead, which the converged cvxpy runs already show.
        variants=(RTI,) if _qp in ("clarabel", "piqp") else (),
        **{"requires": (_qp.removeprefix("cvxpy-"),) if _qp.startswith("cvxpy-") else (_qp,), **_extra},
    ))
