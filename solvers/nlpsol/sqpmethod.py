"""CasADi's own SQP (nlpsol "sqpmethod") on the same NLP as IPOPT: the in-harness reference SQP.

A textbook SQP: the exact Lagrangian Hessian, one QP per iteration, an ℓ1-merit backtracking
line search (CasADi's: after ``max_iter_ls`` failed trials the last one is taken), the
objective scaled as IPOPT scales it (solvers/nlpsol/build.py). The QPs go to ``qp_solver``:

* ``qrqp`` (default): CasADi's active-set QP solver (sparse QR) on the NLP (1)-(5') of
  build.py as it is, the objective bound (4) one row over every stage;
* ``hpipm``: HPIPM's Riccati-based interior point, which needs every constraint to couple one
  stage: the NLP with the running sums (6) of build.py and its stage sizes given explicitly.
  CasADi's hpipm takes the gaps z̃_{k+1} − F̃(z̃_k, u_k) with their identity block as they are
  and returns CasADi's multiplier signs, so nothing is flipped. Its tolerance stays at 1e-8
  (``qp_tol``): at 1e-10 it runs to its iteration limit, at 1e-6 the SQP stalls.
* ``osqp`` is refused with the reason: OSQP takes convex QPs only, the exact Hessian of these
  NLPs is indefinite (OSQP stops at the first QP: "KKT matrix is not quasidefinite", printed
  on stdout), and CasADi 3.8's convexify_strategy ends sqpmethod without a status.

Success: "Solve_Succeeded" (tol_pr and tol_du met), or a stop on a tiny QP step
("Search_Direction_Becomes_Too_Small") or at the iteration limit at a point whose optimality
error (IPOPT's, stat ``kkt``) is at most ``acceptable_tol``: sqpmethod also stops on a tiny step
far from any solution, and dithers at a solution without meeting tol_du. The status is
sqpmethod's own word either way. A warm start
passes the previous multipliers (lam_x0, lam_g0); where it fails with a warm ν > 0 of an
objective bound (4), the solve is repeated once from ν = 0 (:meth:`SqpMethodSolver.solve`).
``time_limit`` stops the SQP between iterations (an iteration callback), both solves together:
status ``timeout``.
"""

from __future__ import annotations

import ctypes
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import casadi as ca
import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from problems.validate import choice, flag, integer, tolerance
from solvers.nlpsol.build import NLP, OptimalityError, multiple_shooting
from solvers.nlpsol.jit import compiled_nlpsol
from solvers.nlpsol.solver import STATS, Built, NlpsolSolver
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, Stat, register
from solvers.result import SolveResult

QP_SOLVERS = ("qrqp", "hpipm")
# sqpmethod's stops that count where its point is acceptable (optimality error ≤ acceptable_tol): a QP
# step below min_step_size (it also stops so far from any solution), or the iteration limit reached
# while the line search dithers at a solution without meeting tol_pr/tol_du.
ACCEPTABLE = ("Search_Direction_Becomes_Too_Small", "Maximum_Iterations_Exceeded")


def _qp_solver(key: str, value: object) -> str:
    if value == "osqp":
        raise ScenarioError(key, 'osqp cannot take these QPs: it needs a convex QP and the exact Hessian is '
                                 'indefinite here ("KKT matrix is not quasidefinite" at the first QP), and '
                                 "CasADi's convexify_strategy fails inside sqpmethod; use qrqp or hpipm")
    return choice(key, value, QP_SOLVERS)


@dataclass(frozen=True)
class SqpMethodOptions(Options):
    tol: float = option(1e-8, tolerance, "primal and dual infeasibility at which the SQP stops (tol_pr, tol_du)")
    max_iter: int = option(100, lambda k, v: integer(k, v, 1, 100_000), "SQP iteration limit")
    qp_solver: str = option("qrqp", _qp_solver, "CasADi conic plugin for the QPs: qrqp or hpipm")
    acceptable_tol: float = option(1e-6, tolerance, "optimality error (stat kkt) at which a stop on a tiny "
                                   "QP step or at max_iter counts as a success")
    qp_tol: float = option(1e-8, tolerance, "the QP solver's own tolerance")
    # 200, not qrqp's 1000: at N = 80 one closed-loop step then takes up to 20 s instead of 60 s (no more failures).
    qp_max_iter: int = option(200, lambda k, v: integer(k, v, 1, 1_000_000), "the QP solver's iteration limit")
    max_iter_ls: int = option(3, lambda k, v: integer(k, v, 0, 1000), "backtracking steps per line search")
    warm_start: bool = option(True, flag, "start from the previous solution's multipliers")
    jit: bool = option(False, flag, "the NLP's functions and derivatives as compiled C (cached on disk)")


class Deadline(ca.Callback):
    """An iteration callback that asks the SQP to stop once ``deadline`` (perf_counter) has passed."""

    def __init__(self, nx: int, ng: int, np_: int) -> None:
        ca.Callback.__init__(self)
        self.sizes = {"x": nx, "lam_x": nx, "g": ng, "lam_g": ng, "p": np_, "lam_p": np_, "f": 1}
        self.deadline = float("inf")
        self.expired = False
        self.construct("deadline", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self.sizes[ca.nlpsol_out(i)], 1)

    def eval(self, arg: list) -> list:
        self.expired = time.perf_counter() > self.deadline
        return [1 if self.expired else 0]


class SqpMethodSolver(NlpsolSolver):
    """sqpmethod with an exact Hessian; the QP solver picks the NLP's form."""

    def __init__(self, name: str, options: Options) -> None:
        super().__init__(name, options)
        self._budget = self.options["time_limit"]  # the next solve's time limit: a retry gets what is left

    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """The solve; a failed warm start with objective-bound multipliers ν is repeated from ν = 0.

        The LO stage 2 (20)-(22) starts at the stage-1 minimiser of J_1, where J_1 = δ − ε and ∇J_1
        lies in the span of the gaps' gradients (3): the linearised bound (4) is degenerate there.
        qrqp takes the previous stage 2's ν > 0 as that row active, its KKT matrix is singular and
        it cycles at a zero step up to qp_max_iter: sqpmethod stops at the start point with
        Search_Direction_Becomes_Too_Small (optimality error ~1e2). ν = 0 (the row inactive, as its
        slack ε says) avoids that but loses ν∇²J_1 in the first Hessians and takes about four times
        the SQP iterations where the warm ν works, so it is the fallback, not the rule. The result
        is the second solve's, with both solves' time, iterations and timing statistics.
        """
        self._budget = self.options["time_limit"]
        first = super().solve(ocp, x0, P, scal, guess)
        if (first.success or first.status == "timeout" or not scal.bounds or not self._warm(guess)
                or guess.nu is None or not np.any(guess.nu)):
            return first
        if self._budget > 0:
            self._budget = max(self._budget - first.solve_time_s, 1e-9)
        second = super().solve(ocp, x0, P, scal, replace(guess, nu=None))
        second.solve_time_s += first.solve_time_s
        second.iterations += first.iterations
        for key in ("solver_s", "qp_s", "eval_s", "build_s"):
            if key in first.stats and key in second.stats:
                second.stats[key] += first.stats[key]
        return second

    def _build(self, ocp: OCP, bounded: tuple[int, ...], warm: bool) -> tuple[ca.Function, NLP, tuple]:
        o = self.options
        structured = o["qp_solver"] == "hpipm"
        if structured and foreign_hpipm():
            raise RuntimeError("process conflict: another libhpipm.so (acados') is loaded in this process and "
                               "CasADi's hpipm plugin would bind to it and crash; run it in a process of its own")
        nlp = multiple_shooting(ocp, bounded, running_sums=structured, objective_scaling=True)
        opts = {
            "expand": True, "print_time": False, "show_eval_warnings": False,
            "hessian_approximation": "exact", "qpsol": o["qp_solver"],
            "qpsol_options": self._qp_options(nlp), "max_iter": o["max_iter"], "max_iter_ls": o["max_iter_ls"],
            "tol_pr": o["tol"], "tol_du": o["tol"], "min_step_size": 1e-12,
            "print_header": False, "print_iteration": False, "print_status": False, "record_time": True,
        }
        deadline = None
        if o["time_limit"] > 0:
            x, g, p = (nlp.problem[k].numel() for k in ("x", "g", "p"))
            deadline = Deadline(x, g, p)
            opts["iteration_callback"] = deadline
        build = compiled_nlpsol if o["jit"] else ca.nlpsol
        return build("sqpmethod", "sqpmethod", nlp.problem, opts), nlp, (deadline, OptimalityError(nlp))

    def _qp_options(self, nlp: NLP) -> dict:
        o = self.options
        tol = o["qp_tol"]
        if o["qp_solver"] == "qrqp":
            return {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
                    "constr_viol_tol": tol, "dual_inf_tol": tol, "max_iter": o["qp_max_iter"]}
        return {"error_on_fail": False, **nlp.structure(),
                "hpipm": {"mode": "robust", "res_g_max": tol, "res_b_max": tol, "res_d_max": tol, "res_m_max": tol,
                          "iter_max": o["qp_max_iter"]}}

    def _prepare(self, built: Built, args: dict) -> float:
        deadline, _ = built.extra
        if deadline is not None:
            deadline.deadline = time.perf_counter() + self._budget
        return built.nlp.scale_objective(args)

    def _report(self, built: Built, stats: dict, elapsed: float, sol: dict, args: dict) -> tuple[str, bool, dict]:
        deadline, error = built.extra
        kkt = float(error(sol, args))
        reported = {"solver_s": float(stats.get("t_wall_total", np.nan)), "qp_s": float(stats.get("t_wall_QP", 0.0)),
                    "eval_s": float(sum(v for k, v in stats.items() if k.startswith("t_wall_nlp"))),
                    "kkt": kkt, "build_s": built.take_build_s()}
        if deadline is not None and deadline.expired:
            return "timeout", False, reported
        status = stats["return_status"]
        success = status == "Solve_Succeeded" or (status in ACCEPTABLE and kkt <= self.options["acceptable_tol"])
        return status, success, reported


def foreign_hpipm() -> bool:
    """Whether a libhpipm.so other than CasADi's is loaded here under that SONAME (acados', unpatched):
    CasADi's hpipm plugin, loaded next, would bind to it and crash (solvers/acados/install.py)."""
    if not hasattr(os, "RTLD_NOLOAD"):
        return False
    try:
        ctypes.CDLL("libhpipm.so", mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
    except OSError:
        return False  # none loaded
    maps = Path("/proc/self/maps")
    return maps.is_file() and "libcasadi_conic_hpipm" not in maps.read_text()


def _unavailable() -> str | None:
    return None if ca.has_nlpsol("sqpmethod") and ca.has_conic("qrqp") else "unavailable: CasADi lacks sqpmethod/qrqp"


register(Backend(
    name="casadi-sqp",
    method="SQP (CasADi nlpsol sqpmethod), exact Hessian, l1-merit line search; QPs by qrqp or HPIPM",
    options=SqpMethodOptions,
    factory=SqpMethodSolver,
    capabilities=Capabilities(objective_bounds=True, state_bounds=True, multipliers=True, rti=False,
                              terminal_inequality=True),
    agreement_tol=1e-6,
    unavailable=_unavailable,
    stats={**STATS, "qp_s": Stat("s", "time inside the QP solver"),
           "kkt": Stat("-", "optimality error at the returned iterate: IPOPT's, objective scaled as IPOPT's")},
    process_conflicts=("libhpipm",),  # qp_solver = "hpipm" loads CasADi's libhpipm.so (solvers/acados)
))
