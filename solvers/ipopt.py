"""IPOPT through CasADi's nlpsol: multiple shooting, exact Hessian, warm start.

The NLP variables are w = (z_0, u_0, z_1, u_1, …, z_N), stage by stage, so the
KKT matrix IPOPT factorises is banded; z_0 = x̂ is a fixed variable (IPOPT removes
it, so the returned z_0 is exact, and its bound multiplier is the multiplier of the
initial condition). The stage parameters, the objective weights c and the bounds δ
are NLP parameters: one nlpsol per OCP, per set of bounded objectives and per
cold/warm start, built once and reused across closed-loop steps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from problems.ocp import OCP, Guess, Scalarization
from problems.validate import choice, flag, integer, tolerance
from solvers.compiled import per_ocp
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, register
from solvers.result import SolveResult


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


class IpoptSolver:
    """The reference backend."""

    def __init__(self, name: str, options: IpoptOptions) -> None:
        self.name = name
        self.options = options.as_dict()

    # -- construction ---------------------------------------------------------------
    def _nlp(self, ocp: OCP, bounded: tuple[int, ...], warm: bool) -> tuple:
        key = ("ipopt", tuple(sorted(self.options.items())), bounded, warm)
        return per_ocp(ocp, key, lambda: self._build(ocp, bounded, warm))

    def _build(self, ocp: OCP, bounded: tuple[int, ...], warm: bool) -> tuple:
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        Z = ca.SX.sym("Z", nx, N + 1)
        U = ca.SX.sym("U", nu, N)
        P = ca.SX.sym("P", ocp.np_stage, N + 1)
        c = ca.SX.sym("c", len(ocp.objectives))
        J = ocp.objective_expressions(Z, U, P)
        f = sum(c[i] * J[i] for i in range(len(J)))
        g = [Z[:, k + 1] - ocp.dynamics(Z[:, k], U[:, k]) for k in range(N)]
        g += [J[j] for j in bounded]  # J_j ≤ δ_j, δ_j as the row's upper bound
        if ocp.terminal_inequality is not None:  # g_N(z_N, p_N) ≤ 0 (problems/ocp.py), rows after the bounds
            g.append(ocp.terminal_inequality(Z[:, N], P[:, N]))
        w = ca.vertcat(*[ca.vertcat(Z[:, k], U[:, k]) for k in range(N)], Z[:, N])
        opts = {
            "expand": True,
            "print_time": False,
            "show_eval_warnings": False,  # a NaN evaluation ends as a failure status, reported once
            "ipopt.sb": "yes",
            "ipopt.print_level": 0,  # IPOPT's log would mix with the JSON on stdout
            "ipopt.tol": self.options["tol"],
            "ipopt.max_iter": self.options["max_iter"],
            "ipopt.acceptable_tol": self.options["acceptable_tol"],
            "ipopt.acceptable_iter": self.options["acceptable_iter"],
            "ipopt.mu_strategy": self.options["mu_strategy"],
            "ipopt.linear_solver": self.options["linear_solver"],
            "ipopt.nlp_scaling_method": self.options["nlp_scaling_method"],
            # Solve the bounds as stated: IPOPT's default relaxes them by 1e-8 relative, and projecting
            # that solution back onto the bounds leaves a KKT error of ~1e-5 (the plant then
            # receives an input off the solved problem's optimum).
            "ipopt.bound_relax_factor": 0.0,
            **({"ipopt.max_wall_time": self.options["time_limit"]} if self.options["time_limit"] > 0 else {}),
        }
        if warm:
            opts.update({
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6,
                "ipopt.warm_start_slack_bound_push": 1e-6,
                "ipopt.mu_init": 1e-4,
            })
        solver = ca.nlpsol("ipopt", "ipopt", {"x": w, "p": ca.vertcat(ca.vec(P), c), "f": f, "g": ca.vertcat(*g)}, opts)
        lb, ub = [], []
        for k in range(N):
            lb += [ocp.lbx, ocp.lbu]  # the z_0 block is overwritten with x̂ at every solve
            ub += [ocp.ubx, ocp.ubu]
        lb.append(ocp.terminal_bounds[0])
        ub.append(ocp.terminal_bounds[1])
        return solver, np.concatenate(lb), np.concatenate(ub)

    # -- solve ----------------------------------------------------------------------
    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """Solve min Σ c_i J_i s.t. the OCP constraints and J_j ≤ δ_j, from ``guess``."""
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        warm = self.options["warm_start"] and guess.lam_dyn is not None
        bounded = tuple(j for j, _ in scal.bounds)
        start = time.perf_counter()
        try:
            solver, lbw, ubw = self._nlp(ocp, bounded, warm)
        except RuntimeError as exc:  # IPOPT refused an option
            return SolveResult.failure(self.name, ocp, guess, _first_line(exc), time.perf_counter() - start)
        lbw, ubw = lbw.copy(), ubw.copy()
        lbw[:nx] = ubw[:nx] = x0
        Z0 = np.array(guess.Z, dtype=float)
        Z0[0] = x0
        zeros = np.zeros(N * nx)
        n_g = ocp.n_terminal_inequality
        args = {
            "x0": _pack(Z0, guess.U), "p": np.concatenate([P.ravel(), np.asarray(scal.weights, float)]),
            "lbx": lbw, "ubx": ubw,
            "lbg": np.concatenate([zeros, np.full(len(bounded), -np.inf), np.full(n_g, -np.inf)]),
            "ubg": np.concatenate([zeros, [d for _, d in scal.bounds], np.zeros(n_g)]),
        }
        if warm:
            lam_z = np.array(guess.lam_z, dtype=float)
            lam_z[0] = guess.lam_dyn[0]
            nu0 = guess.nu if guess.nu is not None and len(guess.nu) == len(bounded) else np.zeros(len(bounded))
            args["lam_x0"] = _pack(lam_z, guess.lam_u)
            args["lam_g0"] = np.concatenate([guess.lam_dyn[1:].ravel(), nu0, np.zeros(n_g)])
        start = time.perf_counter()
        try:
            sol = solver(**args)
        except RuntimeError as exc:  # a failure inside an evaluation
            return SolveResult.failure(self.name, ocp, guess, _first_line(exc), time.perf_counter() - start)
        elapsed = time.perf_counter() - start
        stats = solver.stats()
        w = np.asarray(sol["x"]).ravel()
        Z, U = _unpack(w, N, nx, nu)
        lam_z, lam_u = _unpack(np.asarray(sol["lam_x"]).ravel(), N, nx, nu)
        lam_g = np.asarray(sol["lam_g"]).ravel()
        lam_dyn = np.vstack([lam_z[:1], lam_g[: N * nx].reshape(N, nx)])
        lam_z[0] = 0.0
        J = ocp.evaluate(Z, U, P)
        return SolveResult(
            solver=self.name,
            status="timeout" if stats["return_status"] == "Maximum_WallTime_Exceeded" else stats["return_status"],
            success=bool(stats["success"]) and bool(np.all(np.isfinite(w))),
            Z=Z, U=U, J=J, objective=float(np.dot(scal.weights, J)),
            iterations=int(stats.get("iter_count", 0)), solve_time_s=elapsed,
            lam_dyn=lam_dyn, lam_u=lam_u, lam_z=lam_z, nu=lam_g[N * nx : N * nx + len(bounded)].copy(),
        )


def _first_line(exc: Exception) -> str:
    return f"error: {exc}".splitlines()[0]


def _pack(Z: np.ndarray, U: np.ndarray) -> np.ndarray:
    parts = []
    for k in range(len(U)):
        parts += [Z[k], U[k]]
    parts.append(Z[-1])
    return np.concatenate(parts)


def _unpack(w: np.ndarray, N: int, nx: int, nu: int) -> tuple[np.ndarray, np.ndarray]:
    stride = nx + nu
    Z = np.array([w[k * stride : k * stride + nx] for k in range(N + 1)])
    U = np.array([w[k * stride + nx : (k + 1) * stride] for k in range(N)])
    return Z, U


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
