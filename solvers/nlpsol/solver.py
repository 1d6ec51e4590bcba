"""What the nlpsol backends share: one solver per OCP and key, the solve, the result.

A backend subclasses :class:`NlpsolSolver` and says how to build its nlpsol on the NLP of
solvers/nlpsol/build.py (:meth:`NlpsolSolver._build`), and how to read its status and which
statistics to report (:meth:`NlpsolSolver._report`). The solver is built on the first solve
of an OCP and kept in solvers.compiled.per_ocp under (backend, options, bounded objectives,
cold/warm).
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from problems.ocp import OCP, Guess, Scalarization
from solvers.compiled import per_ocp
from solvers.nlpsol.build import NLP
from solvers.options import Options
from solvers.registry import Stat
from solvers.result import SolveResult

# The statistics FATROP and sqpmethod both report (IPOPT, the reference, reports none).
STATS = {
    "solver_s": Stat("s", "time the solver reports for the solve (FATROP's time_total, sqpmethod's t_wall_total)"),
    "eval_s": Stat("s", "time evaluating functions and derivatives (line search included)"),
    "build_s": Stat("s", "time building functions and QP patterns (first solve of a problem only)"),
}


class Built:
    """A built nlpsol and its NLP; ``build_s`` is reported once, by the first solve that uses it."""

    def __init__(self, solver: ca.Function, nlp: NLP, build_s: float, extra: Any = None) -> None:
        self.solver, self.nlp, self.build_s, self.extra = solver, nlp, build_s, extra

    def take_build_s(self) -> float:
        value, self.build_s = self.build_s, 0.0
        return value


class NlpsolSolver:
    """One CasADi nlpsol backend on the multiple-shooting NLP."""

    def __init__(self, name: str, options: Options) -> None:
        self.name = name
        self.options = options.as_dict()

    # -- what a backend says ----------------------------------------------------------
    def _build(self, ocp: OCP, bounded: tuple[int, ...], warm: bool) -> tuple[ca.Function, NLP, Any]:
        """(nlpsol, its NLP, anything the solve needs besides) for these bounded objectives."""
        raise NotImplementedError

    def _warm(self, guess: Guess) -> bool:
        """Whether this solve starts from the guess's multipliers."""
        return bool(self.options.get("warm_start", True)) and guess.lam_dyn is not None

    def _prepare(self, built: Built, args: dict) -> float:
        """Change the call's inputs in place before the solve; the objective scaling s_f applied (1: none)."""
        return 1.0

    def _report(self, built: Built, stats: dict, elapsed: float, sol: dict, args: dict) -> tuple[str, bool, dict]:
        """(status, success, the record's ``stats``) of a solve from the solver's own stats."""
        return stats["return_status"], bool(stats["success"]), {}

    # -- the solve ----------------------------------------------------------------------
    def nlpsol(self, ocp: OCP, bounded: tuple[int, ...] = (), warm: bool = False) -> ca.Function:
        """The nlpsol that solves this OCP with these bounded objectives (built on first use): its stats."""
        return self._built(ocp, bounded, warm).solver

    def _built(self, ocp: OCP, bounded: tuple[int, ...], warm: bool) -> Built:
        key = (type(self).__name__, tuple(sorted(self.options.items())), bounded, warm)

        def build() -> Built:
            start = time.perf_counter()
            solver, nlp, extra = self._build(ocp, bounded, warm)
            return Built(solver, nlp, time.perf_counter() - start, extra)

        return per_ocp(ocp, key, build)

    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """Solve min Σ c_i J_i s.t. the OCP constraints and J_j ≤ δ_j, from ``guess``."""
        warm = self._warm(guess)
        bounded = tuple(j for j, _ in scal.bounds)
        start = time.perf_counter()
        try:
            built = self._built(ocp, bounded, warm)
        except RuntimeError as exc:  # the solver refused an option or the problem's structure
            return SolveResult.failure(self.name, ocp, guess, first_line(exc), time.perf_counter() - start)
        args = built.nlp.arguments(x0, P, scal, guess, warm)
        s_f = self._prepare(built, args)
        start = time.perf_counter()
        try:
            sol = built.solver(**args)
        except RuntimeError as exc:  # a failure inside an evaluation
            return SolveResult.failure(self.name, ocp, guess, first_line(exc), time.perf_counter() - start)
        elapsed = time.perf_counter() - start
        try:
            stats = built.solver.stats()
        except RuntimeError as exc:  # CasADi could not report how the solve ended (e.g. sqpmethod, no status)
            return SolveResult.failure(self.name, ocp, guess, first_line(exc), elapsed)
        w, Z, U, lam_dyn, lam_u, lam_z, nu = built.nlp.solution(sol, scal, s_f)
        Z[0] = x0  # fixed by its bounds; an SQP's QP step leaves ~1e-27 there
        status, success, reported = self._report(built, stats, elapsed, sol, args)
        J = ocp.evaluate(Z, U, P)
        return SolveResult(
            solver=self.name, status=status, success=success and bool(np.all(np.isfinite(w))),
            Z=Z, U=U, J=J, objective=float(np.dot(scal.weights, J)),
            iterations=int(stats.get("iter_count", 0)), solve_time_s=elapsed,
            lam_dyn=lam_dyn, lam_u=lam_u, lam_z=lam_z, nu=nu, stats=reported,
        )


def first_line(exc: Exception) -> str:
    return f"error: {exc}".splitlines()[0]

