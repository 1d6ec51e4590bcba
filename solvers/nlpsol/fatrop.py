"""FATROP through CasADi's nlpsol: the structured interior-point method on the same NLP as IPOPT.

FATROP (Vanroye et al., 2023) is an IPOPT-like filter line-search interior-point method whose
linear systems are solved by a Riccati recursion over the stages instead of a sparse LDLᵀ:
its cost grows linearly in N. It needs the NLP in stage form, and it gets it explicitly
(``structure_detection = "manual"``: nx, nu and ng of every stage, N), so a wrong layout is an
error at construction and never a silent dense solve:

* w = (z̃_0, u_0, …, z̃_N) and the gaps z̃_{k+1} − F̃(z̃_k, u_k) of solvers/nlpsol/build.py (1)-(3);
* LO stage 2's J_j ≤ δ_j, which couples every stage, as the running sums (6) of build.py: one
  more state per bounded objective and one constraint of stage N;
* z_0 = x̂, the input bounds, the state bounds and the terminal set as bounds on w (FATROP
  makes equal bounds equality constraints of their stage).

Three things of the interface shape the solve:

* FATROP scales nothing: the objective gets IPOPT's gradient-based scaling (build.py), without
  which FATROP stalls on LO stage 2 where IPOPT does not (authors-lo-section5, waypoints-ws);
* FATROP relaxes every inequality bound by min(10⁻⁸·max(1, |b|), 10⁻⁴), as IPOPT's default
  bound_relax_factor, and takes no option to stop it (the closed loop rejects an input beyond
  its bound by 10⁻⁹): the bounds are passed tightened by that amount, so the relaxed ones are
  the problem's (J_j ≤ δ_j included);
* CasADi's FATROP takes no initial multipliers (and builds its solver anew at every call): a
  warm start is the previous primal solution with a smaller initial barrier (``warm_mu_init``).
  It has no wall-time option either: ``time_limit`` is applied to the solve's duration after
  it returns (status ``timeout``, both passes below together); the solve itself is bounded by
  ``max_iter`` only.

**A warm ν through the objective** (:meth:`FatropSolver.solve`). LO stage 2 starts at the stage-1
minimiser, where J_1 ≤ δ is degenerate (its linearisation hardly binds) and its multiplier in
the NLP, s_f·ν/σ, is large (10³ to 10⁹). Started from ν = 0, FATROP's first Newton steps miss
ν∇²J_1: they leave J_1 ≤ δ by orders of magnitude (inf_pr 10⁻³ → 10²), and the filter line
search and the restoration phase fail: Line_Search_Failed on 10 of 100 steps of paper-lo at
N = 20, 9 of the first 20 at N = 40, and the restoration phase then never returns (N = 25 to 40,
and N = 10 with ε_rel = 0.1 or ε = 0.1, 1, within 100 steps). IPOPT gets the previous ν from
lam_g0 and solves them all; FATROP ignores lam_g0, and warm_mu_init = 0.1, bound_push = 10⁻⁶ or
lam_max = 10¹² do not cure it. It gets ν as weight instead: a warm solve with bounded objectives
and a previous ν > 0 first minimises f + ν̂ᵀJ_bounded, ν̂ = ``nu_shift``·ν, under the same
constraints. Its Lagrangian is the problem's with ν = ν̂ + μ (μ: the multiplier it returns), so
its KKT point is the problem's, up to a complementarity ν·(δ − J) = (1 + ν̂/μ)·μ·(δ − J): that
pass is kept where it succeeded with ν̂ ≤ ``SHIFT_KEPT``·μ (the bound active, the
complementarity at most eleven times FATROP's own), ν = ν̂ + μ reported; stage 2 then takes
10 to 25 iterations instead of 50 to 200. Otherwise (a failure, or ν fell below ν̂ and the bound
left its limit) the problem is solved as it is from the same start: stat ``passes`` = 2, the
second pass's result with both passes' time, iterations and timing statistics.

LO with ε = 0 (δ = J1*) stays ill-posed: J_1 ≤ J1* has no interior and in general no finite ν
(IPOPT's grows from 6·10⁴ to 4·10¹⁰ over 30 steps of the fuzz's case); FATROP fails about half
of those steps (29 of 30 from ν = 0), IPOPT a sixth.

``jit``: the NLP's functions as compiled C, cached on disk (solvers/nlpsol/jit.py).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from problems.validate import flag, integer, number, tolerance
from solvers.nlpsol.build import NLP, multiple_shooting
from solvers.nlpsol.jit import compiled_nlpsol
from solvers.nlpsol.solver import STATS, Built, NlpsolSolver
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, Stat, register
from solvers.result import SolveResult

# FATROP's bound relaxation (not an option in the FATROP that CasADi ships), as IPOPT's:
# b ∓ min(RELAX·max(1, |b|), RELAX_CAP), the cap being its constr_viol_tol (default 1e-4).
RELAX, RELAX_CAP = 1e-8, 1e-4
# The weighted pass is kept where ν̂ ≤ SHIFT_KEPT·μ: ν (δ − J) is then at most 1 + SHIFT_KEPT times
# the complementarity FATROP reached on μ (module docstring, "A warm ν through the objective").
SHIFT_KEPT = 10.0
RETURN_FLAGS = {0: "Success", 1: "Maximum_Iterations_Exceeded", 2: "Stop_At_Acceptable_Point",
                3: "Local_Infeasibility", 4: "Line_Search_Failed", 5: "Error_In_Step_Computation"}


def _mu(key: str, value: object) -> float:
    value = number(key, value, positive=True)
    if value > 1e3:
        raise ScenarioError(key, f"must be at most 1000, got {value:g}")
    return value


def _fraction(key: str, value: object) -> float:
    value = number(key, value)
    if not 0.0 <= value < 1.0:
        raise ScenarioError(key, f"must be in [0, 1), got {value:g}")
    return value


@dataclass(frozen=True)
class FatropOptions(Options):
    tol: float = option(1e-8, tolerance, "FATROP's overall KKT tolerance")
    max_iter: int = option(200, lambda k, v: integer(k, v, 1, 100_000), "iteration limit")
    acceptable_iter: int = option(15, lambda k, v: integer(k, v, 0, 100_000), "acceptable iterates before stopping")
    mu_init: float = option(0.1, _mu, "initial barrier parameter of a cold start (IPOPT's default)")
    warm_mu_init: float = option(1e-4, _mu, "initial barrier parameter of a warm start (previous primal solution)")
    warm_start: bool = option(True, flag, "start from a previous solution with warm_mu_init")
    nu_shift: float = option(0.5, _fraction,
                             "fraction of a warm start's ν that a bounded objective first gets as weight (0: none)")
    jit: bool = option(False, flag, "the NLP's functions and derivatives as compiled C (cached on disk)")


class FatropSolver(NlpsolSolver):
    """FATROP on the stage-structured NLP."""

    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """The solve; a warm one with bounded objectives and a previous ν > 0 first with ν̂ as weight."""
        shift = self._shift(scal, guess)
        if shift is None:
            return self._counted(super().solve(ocp, x0, P, scal, guess), 1)
        weights = np.array(scal.weights, dtype=float)
        weights[[j for j, _ in scal.bounds]] += shift
        first = super().solve(ocp, x0, P, replace(scal, weights=tuple(weights)), guess)
        if first.success and len(first.nu) and np.all(shift <= SHIFT_KEPT * first.nu):
            first.nu = first.nu + shift
            first.objective = float(np.dot(scal.weights, first.J))
            return self._counted(first, 1)
        if first.status == "timeout":
            return self._counted(first, 1)
        second = super().solve(ocp, x0, P, scal, guess)
        second.solve_time_s += first.solve_time_s
        second.iterations += first.iterations
        for key in ("solver_s", "eval_s", "riccati_s", "build_s"):
            if key in first.stats and key in second.stats:
                second.stats[key] += first.stats[key]
        limit = self.options["time_limit"]
        if limit > 0 and second.solve_time_s > limit:
            second.status, second.success = "timeout", False
        return self._counted(second, 2)

    def _shift(self, scal: Scalarization, guess: Guess) -> np.ndarray | None:
        """ν̂ of the bounded objectives for this solve, or None where there is none to move."""
        if not scal.bounds or self.options["nu_shift"] == 0.0 or not self._warm(guess) or guess.nu is None:
            return None
        nu = np.asarray(guess.nu, dtype=float)
        if nu.shape != (len(scal.bounds),) or not np.all(np.isfinite(nu)) or not np.any(nu > 0):
            return None
        return self.options["nu_shift"] * np.maximum(nu, 0.0)

    @staticmethod
    def _counted(result: SolveResult, passes: int) -> SolveResult:
        result.stats = {**result.stats, "passes": float(passes)}
        return result

    def _build(self, ocp: OCP, bounded: tuple[int, ...], warm: bool) -> tuple[ca.Function, NLP, None]:
        nlp = multiple_shooting(ocp, bounded, running_sums=True, objective_scaling=True)
        o = self.options
        opts = {
            "expand": True, "print_time": False, "show_eval_warnings": False,
            "structure_detection": "manual", **nlp.structure(),
            "fatrop": {"tol": o["tol"], "max_iter": o["max_iter"], "acceptable_iter": o["acceptable_iter"],
                       "mu_init": o["warm_mu_init"] if warm else o["mu_init"], "print_level": 0},
        }
        build = compiled_nlpsol if o["jit"] else ca.nlpsol
        return build("fatrop", "fatrop", nlp.problem, opts), nlp, None

    def _prepare(self, built: Built, args: dict) -> float:
        """IPOPT's objective scaling; every inequality bound tightened so that FATROP's relaxation lands on it."""
        args["lbx"], args["ubx"] = tightened(args["lbx"], args["ubx"])
        args["lbg"], args["ubg"] = tightened(args["lbg"], args["ubg"])
        return built.nlp.scale_objective(args)

    def _report(self, built: Built, stats: dict, elapsed: float, sol: dict, args: dict) -> tuple[str, bool, dict]:
        f = stats["fatrop"]
        evals = sum(f[k] for k in ("eval_hess_time", "eval_jac_time", "eval_cv_time", "eval_grad_time",
                                   "eval_obj_time"))
        reported = {"solver_s": float(f["time_total"]), "eval_s": float(evals),
                    "riccati_s": float(f["compute_sd_time"]), "build_s": built.take_build_s()}
        limit = self.options["time_limit"]
        if limit > 0 and elapsed > limit:
            return "timeout", False, reported
        code = int(f["return_flag"])  # success as IPOPT's: converged, or stopped at an acceptable point
        return RETURN_FLAGS.get(code, f"return_flag {code}"), code in (0, 2), reported


def tightened(lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds b' that FATROP relaxes to b (every finite inequality bound; equalities kept)."""
    lb0, ub0 = lb, ub
    lb, ub = np.array(lb, dtype=float), np.array(ub, dtype=float)
    inequality = lb != ub
    for bound, sign in ((lb, 1.0), (ub, -1.0)):
        free = inequality & np.isfinite(bound)
        b = bound[free]
        moved = b.copy()
        for _ in range(3):  # a fixed point: max(1, |b'|) hardly depends on b'
            moved = b + sign * np.minimum(RELAX * np.maximum(1.0, np.abs(moved)), RELAX_CAP)
        bound[free] = moved
    crossed = lb > ub  # a box narrower than the relaxation: left as it is
    lb[crossed], ub[crossed] = np.asarray(lb0)[crossed], np.asarray(ub0)[crossed]
    return lb, ub


def _unavailable() -> str | None:
    return None if ca.has_nlpsol("fatrop") else "unavailable: CasADi was built without the fatrop plugin"


register(Backend(
    name="fatrop",
    method="structured interior point (FATROP, CasADi nlpsol), Riccati over the stages, exact Hessian",
    options=FatropOptions,
    factory=FatropSolver,
    capabilities=Capabilities(objective_bounds=True, state_bounds=True, multipliers=True, rti=False,
                              terminal_inequality=True),
    agreement_tol=1e-6,
    unavailable=_unavailable,
    stats={**STATS, "riccati_s": Stat("s", "FATROP's search-direction time: the Riccati factorisation and solves"),
           "passes": Stat("-", "FATROP runs in the solve: 2 where a warm bounded one with ν̂ as weight was not kept "
                               "and the problem was solved as it is (times and iterations: both runs')")},
))
