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
  it returns (status ``timeout``); the solve itself is bounded by ``max_iter`` only.

``jit``: the NLP's functions as compiled C, cached on disk (solvers/nlpsol/jit.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP
from problems.validate import flag, integer, number, tolerance
from solvers.nlpsol.build import NLP, multiple_shooting
from solvers.nlpsol.jit import compiled_nlpsol
from solvers.nlpsol.solver import STATS, Built, NlpsolSolver
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, Stat, register

# FATROP's bound relaxation (not an option in the FATROP that CasADi ships), as IPOPT's:
# b ∓ min(RELAX·max(1, |b|), RELAX_CAP), the cap being its constr_viol_tol (default 1e-4).
RELAX, RELAX_CAP = 1e-8, 1e-4
RETURN_FLAGS = {0: "Success", 1: "Maximum_Iterations_Exceeded", 2: "Stop_At_Acceptable_Point",
                3: "Local_Infeasibility", 4: "Line_Search_Failed", 5: "Error_In_Step_Computation"}


def _mu(key: str, value: object) -> float:
    value = number(key, value, positive=True)
    if value > 1e3:
        raise ScenarioError(key, f"must be at most 1000, got {value:g}")
    return value


@dataclass(frozen=True)
class FatropOptions(Options):
    tol: float = option(1e-8, tolerance, "FATROP's overall KKT tolerance")
    max_iter: int = option(200, lambda k, v: integer(k, v, 1, 100_000), "iteration limit")
    acceptable_iter: int = option(15, lambda k, v: integer(k, v, 0, 100_000), "acceptable iterates before stopping")
    mu_init: float = option(0.1, _mu, "initial barrier parameter of a cold start (IPOPT's default)")
    warm_mu_init: float = option(1e-4, _mu, "initial barrier parameter of a warm start (previous primal solution)")
    warm_start: bool = option(True, flag, "start from a previous solution with warm_mu_init")
    jit: bool = option(False, flag, "the NLP's functions and derivatives as compiled C (cached on disk)")


class FatropSolver(NlpsolSolver):
    """FATROP on the stage-structured NLP."""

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
    stats={**STATS, "riccati_s": Stat("s", "FATROP's search-direction time: the Riccati factorisation and solves")},
))
