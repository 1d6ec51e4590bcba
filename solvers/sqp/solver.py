"""The SQP backend object: its per-OCP model and QP solvers, the guarded solve, the result."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from solvers.compiled import per_ocp
from solvers.result import SolveResult
from solvers.sqp.loop import Iteration
from solvers.sqp.model import Model, SolveData
from solvers.sqp.qp import CONDENSED_KINDS, CONE_KINDS, QP_KINDS, QPStructure, make_qp

if TYPE_CHECKING:
    from solvers.sqp import SQPOptions


# qp_form "auto": the condensed QP up to this horizon. Measured per QP (paper-ws, one SQP iterate, both
# forms alternated in one process): at N = 10 the condensed QP takes 0.1-0.6 of the sparse one's time with
# PIQP and 0.6-0.9 with Clarabel; at N = 15 about even with PIQP (1.07), 0.67 with Clarabel; at N = 20 and
# beyond it is slower (Clarabel 1.6-13x), and its O(N²) products, large enough for multithreaded BLAS,
# stall on a busy machine.
CONDENSE_MAX_N = 12


class SQPSolver:
    """SQP backend; ``qp`` picks the subproblem solver (see solvers/sqp/qp)."""

    def __init__(self, name: str, options: "SQPOptions", qp: str = "clarabel") -> None:
        if qp not in QP_KINDS:
            raise ScenarioError("solver", f"unknown QP solver {qp!r} (known: {', '.join(QP_KINDS)})")
        self.qp_kind = qp
        self.name = name
        self.options = options
        if options.objective_bound == "cone" and qp not in CONE_KINDS:
            raise ScenarioError("solver.objective_bound", f"{qp} takes no second-order cone: use 'linear'")
        if options.qp_form == "condensed" and qp not in CONDENSED_KINDS:
            raise ScenarioError("solver.qp_form", f"{qp} has no condensed form (only {', '.join(CONDENSED_KINDS)})")
        hess = options.hessian
        if hess == "auto":
            hess = "gauss-newton" if options.mode == "rti" else "exact"
        self.exact = hess == "exact"
        self.capture: list | None = None  # set to a list to keep every (QPStructure, QPData, QPSolution)
        self.trace: list[tuple[float, float]] = []  # (KKT residual, step length) per iteration of the last solve
        # The QP solvers keep state between solves (see solvers/sqp/qp): they are this solver's own,
        # cached per OCP under this token; the model is stateless and shared by equal options.
        self._owner = object()

    # -- structure (built once per OCP and set of bounded objectives) -----------------
    def _cone(self) -> bool:
        ob = self.options.objective_bound
        return ob == "cone" or (ob == "auto" and self.qp_kind in CONE_KINDS)

    def _model(self, ocp: OCP, cones: tuple[int, ...]) -> Model:
        exact, jit = self.exact, self.options.jit
        return per_ocp(ocp, ("sqp-model", cones, exact, jit), lambda: Model(ocp, cones, exact, jit))

    def _form(self, N: int) -> str:
        form = self.options.qp_form
        if form == "auto":
            form = "condensed" if self.qp_kind in CONDENSED_KINDS and N <= CONDENSE_MAX_N else "sparse"
        return form

    def _qp(self, ocp: OCP, model: Model, with_cones: bool, n_linear: int):
        """The QP solver for the model's cones (or none) and n_linear linearised bounds."""
        cone_sizes = tuple(model.nr) if with_cones else ()
        form = self._form(model.N)

        def build():
            s = QPStructure(model.N, model.nx, model.nu, tuple(np.nonzero(np.isfinite(model.lbw))[0]),
                            tuple(np.nonzero(np.isfinite(model.ubw))[0]), cone_sizes, n_linear,
                            tuple(np.nonzero(np.isfinite(model.lbw) & (model.lbw == model.ubw))[0]),
                            model.a_pattern, model.b_pattern, model.h_pattern, model.hn_pattern)
            tol = self.options.qp_tol or max(1e-10, min(1e-9, 0.1 * self.options.tol))
            return make_qp(self.qp_kind, s, tol, self.options.qp_max_iter, form, self.options.jit)

        return per_ocp(ocp, ("sqp-qp", self._owner, model.cones if with_cones else (), n_linear, form), build)

    # -- solve --------------------------------------------------------------------------
    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """Solve min Σ c_i J_i s.t. the OCP constraints and J_j ≤ δ_j (18b, 20), from ``guess``."""
        start = time.perf_counter()
        try:
            return self._solve(ocp, np.asarray(x0, float), np.asarray(P, float), scal, guess, start)
        except (RuntimeError, np.linalg.LinAlgError, ValueError, ArithmeticError) as exc:
            status = f"error: {type(exc).__name__}: {exc}".splitlines()[0]
            return SolveResult.failure(self.name, ocp, guess, status, time.perf_counter() - start)

    def _solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess,
               start: float) -> SolveResult:
        bounded = tuple(j for j, _ in scal.bounds)
        delta = np.array([d for _, d in scal.bounds], dtype=float)
        cones = bounded if self._cone() else ()
        t0 = time.perf_counter()
        model = self._model(ocp, cones)
        qp = self._qp(ocp, model, bool(cones), 0 if cones else len(bounded))
        # Near a solution the cone hands over to the linearised bound (exact Hessian, fast local convergence).
        qp_local = self._qp(ocp, model, False, len(bounded)) if cones and self.exact else qp
        build_s = time.perf_counter() - t0  # first call only: compilation and QP setup
        # Each solve sets its QP solvers up on its first subproblem and updates them in place after: its answer
        # does not depend on the solves before it. Clarabel keeps the equilibration of the data it was built
        # with; built at an earlier step, it gave "Solved" steps the line search cut to α ≈ 5e-10 at every
        # iteration, to max_iter (paper-lo step 185 and authors-lo step 83, LO stage 2 at ν ≈ 3e4–5e5; built
        # afresh: converged in 3 and 5 iterations).
        qp.reset()
        qp_local.reset()
        if not all(np.isfinite(a).all() for a in (x0, P, delta, guess.Z, guess.U)):
            return SolveResult.failure(self.name, ocp, guess, "invalid_input: non-finite x0, P, bound or guess",
                                       time.perf_counter() - start)
        data = SolveData(model, x0, P, np.asarray(scal.weights, dtype=float), bounded, delta)
        self.trace = []
        run = Iteration(self.options, self.exact, data, qp, qp_local, cones, guess, self.capture, self.trace,
                        self.qp_kind)
        run.run()
        return self._result(run, start, build_s)

    def _result(self, run: Iteration, start: float, build_s: float) -> SolveResult:
        elapsed = time.perf_counter() - start
        model, c = run.data.model, run.data.c
        Z, U = model.split(run.w)
        lam_z = np.zeros((model.N + 1, model.nx))
        lam_z[1:] = run.lam_b[model.iz[1:]]
        J = run.J if run.J is not None else run.ev.J if run.ev is not None else np.full(model.no, np.nan)
        stats = {"qp_s": run.t_qp, "qp_solver_s": run.t_qp_solver, "eval_s": run.t_eval, "convexify_s": run.t_conv,
                 "overhead_s": max(0.0, elapsed - build_s - run.t_qp - run.t_eval - run.t_conv),
                 "kkt": float(run.kkt), "build_s": build_s, "convexified_stages": float(run.n_modified),
                 "elastic_qps": float(run.n_elastic), "proximal_qps": float(run.n_proximal),
                 "rti_rollouts": float(run.n_rollout)}
        return SolveResult(
            solver=self.name, status=run.status, success=run.success, Z=Z, U=U, J=np.array(J, float),
            objective=float(np.dot(c, J)), iterations=run.it, solve_time_s=elapsed,
            lam_dyn=run.lam, lam_u=run.lam_b[model.iu].copy(), lam_z=lam_z, nu=run.nu.copy(), stats=stats,
        )
