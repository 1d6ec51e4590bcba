"""IPOPT through CasADi's nlpsol: multiple shooting, exact Hessian, warm start.

The NLP variables are w = (z_0, u_0, z_1, u_1, …, z_N), stage by stage, so the
KKT matrix IPOPT factorises is banded; z_0 = x̂ is a fixed variable (IPOPT removes
it, so the returned z_0 is exact, and its bound multiplier is the multiplier of the
initial condition). The stage parameters and the objective weights c are NLP
parameters, the bounds δ enter as constraint bounds: one nlpsol per OCP, per
"with or without objective bounds" and per cold/warm start, built once and reused
across closed-loop steps.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from solvers.result import SolveResult

DEFAULTS: dict[str, Any] = {
    "tol": 1e-8,  # IPOPT's overall KKT tolerance (scaled)
    "max_iter": 200,
    "acceptable_tol": 1e-6,
    "acceptable_iter": 15,
    "mu_strategy": "monotone",
    "linear_solver": "mumps",
    "nlp_scaling_method": "gradient-based",
    "print_level": 0,
    "warm_start": True,  # use the previous solution's multipliers and a small initial μ
}


class IpoptSolver:
    """The reference backend."""

    name = "ipopt"

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        self.options = dict(DEFAULTS)
        for key, value in (options or {}).items():
            if key not in DEFAULTS:
                raise ScenarioError(f"solver.{key}", f"unknown option for ipopt (known: {', '.join(DEFAULTS)})")
            if not isinstance(value, type(DEFAULTS[key])) and not (
                isinstance(DEFAULTS[key], float) and isinstance(value, int) and not isinstance(value, bool)
            ):
                raise ScenarioError(f"solver.{key}", f"must be of type {type(DEFAULTS[key]).__name__}")
            self.options[key] = value
        self._cache: dict[tuple, tuple] = {}

    # -- construction ---------------------------------------------------------------
    def _nlp(self, ocp: OCP, n_bounds: int, warm: bool):
        key = (id(ocp), n_bounds, warm)
        if key in self._cache:
            return self._cache[key][1:]
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        Z = ca.SX.sym("Z", nx, N + 1)
        U = ca.SX.sym("U", nu, N)
        P = ca.SX.sym("P", ocp.np_stage, N + 1)
        c = ca.SX.sym("c", len(ocp.objectives))
        J = ocp.objective_expressions(Z, U, P)
        f = sum(c[i] * J[i] for i in range(len(J)))
        g = []
        for k in range(N):
            g.append(Z[:, k + 1] - ocp.dynamics(Z[:, k], U[:, k]))
        w = ca.vertcat(*[ca.vertcat(Z[:, k], U[:, k]) for k in range(N)], Z[:, N])
        p = ca.vertcat(ca.vec(P), c)
        # With bounds, every J_i is a constraint row J_i ≤ ub_i; rows of unbounded objectives get
        # ub_i = inf, which IPOPT drops, so one nlpsol serves any choice of bounded objective.
        n_obj = len(J)
        gJ = [ca.vertcat(*J)] if n_bounds else []
        opts = {
            "expand": True,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.print_level": self.options["print_level"],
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
        }
        if warm:
            opts.update({
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6,
                "ipopt.warm_start_slack_bound_push": 1e-6,
                "ipopt.mu_init": 1e-4,
            })
        solver = ca.nlpsol("ipopt", "ipopt", {"x": w, "p": p, "f": f, "g": ca.vertcat(*g, *gJ)}, opts)
        lbw, ubw = self._variable_bounds(ocp)
        entry = (ocp, solver, lbw, ubw, n_obj if n_bounds else 0)
        self._cache[key] = entry
        return entry[1:]

    @staticmethod
    def _variable_bounds(ocp: OCP) -> tuple[np.ndarray, np.ndarray]:
        lb, ub = [], []
        for k in range(ocp.N + 1):
            # z_0 = x̂ enters as a fixed variable (set per solve; IPOPT removes it, so z_0 is exact).
            lb.append(ocp.lbx)
            ub.append(ocp.ubx)
            if k < ocp.N:
                lb.append(ocp.lbu)
                ub.append(ocp.ubu)
        return np.concatenate(lb), np.concatenate(ub)

    # -- solve ----------------------------------------------------------------------
    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """Solve min Σ c_i J_i s.t. the OCP constraints and J_j ≤ δ_j, from ``guess``."""
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        warm = self.options["warm_start"] and guess.lam_dyn is not None
        n_bounds = 1 if scal.bounds else 0
        solver, lbw, ubw, n_rows = self._nlp(ocp, n_bounds, warm)
        ubJ = np.full(n_rows, np.inf)
        for j, delta in scal.bounds:
            ubJ[j] = delta
        lbg = np.concatenate([np.zeros(N * nx), np.full(n_rows, -np.inf)])
        ubg = np.concatenate([np.zeros(N * nx), ubJ])
        p = np.concatenate([P.ravel(), np.asarray(scal.weights, float)])
        lbw, ubw = lbw.copy(), ubw.copy()
        lbw[:nx] = ubw[:nx] = x0
        Z0 = np.array(guess.Z, dtype=float)
        Z0[0] = x0
        args = {"x0": _pack(Z0, guess.U), "p": p, "lbx": lbw, "ubx": ubw, "lbg": lbg, "ubg": ubg}
        if warm:
            lam_z = np.array(guess.lam_z, dtype=float)
            lam_z[0] = guess.lam_dyn[0]
            args["lam_x0"] = _pack(lam_z, guess.lam_u)
            lam_J = np.zeros(n_rows)
            if guess.nu is not None and n_rows:
                for (j, _), nu_j in zip(scal.bounds, guess.nu):
                    lam_J[j] = nu_j
            args["lam_g0"] = np.concatenate([guess.lam_dyn[1:].ravel(), lam_J])
        start = time.perf_counter()
        try:
            sol = solver(**args)
        except RuntimeError as exc:  # NaN in the data or a failure inside the evaluation
            return _failure(self.name, ocp, guess, f"error: {exc}".splitlines()[0], time.perf_counter() - start)
        elapsed = time.perf_counter() - start
        stats = solver.stats()
        w = np.asarray(sol["x"]).ravel()
        Z, U = _unpack(w, N, nx, nu)
        lam_z, lam_u = _unpack(np.asarray(sol["lam_x"]).ravel(), N, nx, nu)
        lam_g = np.asarray(sol["lam_g"]).ravel()
        nu_mult = np.array([lam_g[N * nx + j] for j, _ in scal.bounds])
        lam_dyn = np.vstack([lam_z[:1], lam_g[: N * nx].reshape(N, nx)])
        lam_z[0] = 0.0
        J = ocp.evaluate(Z, U, P)
        return SolveResult(
            solver=self.name,
            status=stats["return_status"],
            success=bool(stats["success"]) and bool(np.all(np.isfinite(w))),
            Z=Z, U=U, J=J, objective=float(np.dot(scal.weights, J)),
            iterations=int(stats.get("iter_count", 0)), solve_time_s=elapsed,
            lam_dyn=lam_dyn, lam_u=lam_u, lam_z=lam_z, nu=nu_mult,
        )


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


def _failure(name: str, ocp: OCP, guess: Guess, status: str, elapsed: float) -> SolveResult:
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    return SolveResult(
        solver=name, status=status, success=False, Z=guess.Z, U=guess.U,
        J=np.full(len(ocp.objectives), np.nan), objective=float("nan"), iterations=0, solve_time_s=elapsed,
        lam_dyn=np.zeros((N + 1, nx)), lam_u=np.zeros((N, nu)), lam_z=np.zeros((N + 1, nx)), nu=np.array([]),
    )
