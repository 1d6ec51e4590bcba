"""IPOPT through CasADi's nlpsol: multiple shooting, exact Hessian, warm start.

The NLP is solvers/nlpsol/build.py's (1)-(5'), w = (z_0, u_0, z_1, u_1, …, z_N) stage by stage,
so the KKT matrix IPOPT factorises is banded; z_0 = x̂ is a fixed variable (IPOPT removes
it, so the returned z_0 is exact, and its bound multiplier is the multiplier of the
initial condition). J_j ≤ δ_j are rows over every stage, the terminal inequality rows after
them. The stage parameters, the objective weights c and the bounds δ are NLP parameters:
one nlpsol per OCP, per set of bounded objectives and per cold/warm start, built once and
reused across closed-loop steps. ``time_limit`` is IPOPT's max_wall_time (status ``timeout``).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from problems.ocp import OCP
from problems.validate import choice, flag, integer, tolerance
from solvers.nlpsol.build import NLP, multiple_shooting
from solvers.nlpsol.solver import Built, NlpsolSolver
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, register


@dataclass(frozen=True)
class IpoptOptions(Options):
    tol: float = option(1e-8, tolerance, "IPOPT's overall (scaled) KKT tolerance")
    max_iter: int = option(200, lambda k, v: integer(k, v, 0, 100_000), "iteration limit")
    acceptable_tol: float = option(1e-6, tolerance, "IPOPT's acceptable tolerance")
    acceptable_iter: int = option(15, lambda k, v: integer(k, v, 0, 100_000), "acceptable iterates before stopping")
    mu_strategy: str = option("monotone", lambda k, v: choice(k, v, ("monotone", "adaptive")), "barrier update")
    linear_solver: str = option("mumps", lambda k, v: choice(k, v, ("mumps",)), "the one CasADi's wheels ship")
    nlp_scaling_method: str = option("gradient-based", lambda k, v: choice(k, v, ("gradient-based", "none")),
                                     "IPOPT's problem scaling")
    warm_start: bool = option(True, flag, "the previous solution's multipliers and a small initial barrier")


class IpoptSolver(NlpsolSolver):
    """The reference backend."""

    def _build(self, ocp: OCP, bounded: tuple[int, ...], warm: bool) -> tuple[ca.Function, NLP, None]:
        nlp = multiple_shooting(ocp, bounded)
        return ca.nlpsol("ipopt", "ipopt", nlp.problem, self._nlpsol_options(warm)), nlp, None

    def _nlpsol_options(self, warm: bool) -> dict:
        o = self.options
        opts = {
            "expand": True,
            "print_time": False,
            "show_eval_warnings": False,  # a NaN evaluation ends as a failure status, reported once
            "ipopt.sb": "yes",
            "ipopt.print_level": 0,  # IPOPT's log would mix with the JSON on stdout
            "ipopt.tol": o["tol"],
            "ipopt.max_iter": o["max_iter"],
            "ipopt.acceptable_tol": o["acceptable_tol"],
            "ipopt.acceptable_iter": o["acceptable_iter"],
            "ipopt.mu_strategy": o["mu_strategy"],
            "ipopt.linear_solver": o["linear_solver"],
            "ipopt.nlp_scaling_method": o["nlp_scaling_method"],
            # Solve the bounds as stated: IPOPT's default relaxes them by 1e-8 relative, and projecting
            # that solution back onto the bounds leaves a KKT error of ~1e-5 (the plant then
            # receives an input off the solved problem's optimum).
            "ipopt.bound_relax_factor": 0.0,
        }
        if o["time_limit"] > 0:
            opts["ipopt.max_wall_time"] = o["time_limit"]
        if warm:
            opts.update({
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6,
                "ipopt.warm_start_slack_bound_push": 1e-6,
                "ipopt.mu_init": 1e-4,
            })
        return opts

    def _report(self, built: Built, stats: dict, elapsed: float, sol: dict, args: dict) -> tuple[str, bool, dict]:
        if stats["return_status"] == "Maximum_WallTime_Exceeded":
            return "timeout", False, {}
        return stats["return_status"], bool(stats["success"]), {}


register(Backend(
    name="ipopt",
    method="interior point (CasADi nlpsol), multiple shooting, exact Hessian",
    options=IpoptOptions,
    factory=IpoptSolver,
    capabilities=Capabilities(objective_bounds=True, state_bounds=True, multipliers=True, rti=False,
                              terminal_inequality=True),
    agreement_tol=1e-6,
    reference_options={"tol": 1e-10},  # the reference: IPOPT at tight tolerance
))
