"""Pontryagin (PMP) shooting backends: the barrier-Hamiltonian conditions (17) solved for U.

For inputs U = col(u_0 … u_{N−1}) and z_0 = x̂ (17d), with the Hamiltonian

    H_k = ℓ_k(z_k, u_k) + λ_{k+1}ᵀ h(z_k, u_k) − γ (b1(u_k) + b2(u_k)),
    ℓ_k = Σ_i c_i r_iᵀ diag(W_i,k) r_i,   E = Σ_i c_i r_i,Nᵀ diag(W_i,N) r_i,N,
    b1 = Σ_j log(u(j) − lbu(j)),  b2 = Σ_j log(ubu(j) − u(j))   (infinite bounds skipped),

    states      z_{k+1} = h(z_k, u_k)                       (17a), h = ocp.dynamics
    costates    λ_N = ∇E(z_N)                                (17c)
                λ_k = ∇_z ℓ_k + (∂h/∂z)ᵀ λ_{k+1}             the exact discrete adjoint of h
    stationarity H_ω,k = ∇_u ℓ_k + (∂h/∂u)ᵀ λ_{k+1} − γ ∇(b1 + b2) = 0      (17e)

The paper prints the costate recursion (17b) in its Euler form λ_k = λ_{k+1} + H_ξᵀ Δt
(h = z + Δt f); here it is the adjoint of whatever h the OCP uses, so that H_ω is
exactly the gradient of the barrier objective Φ(U) = Σ c_i J_i(U) − γ Σ_k (b1 + b2)(u_k)
of the single-shooting problem, its Jacobian is Φ's Hessian, and the solution is the
NLP backends' solution up to the barrier bias (→ 0 with γ: O(γ) where a bound's multiplier
is well away from 0, O(√γ) on a bound that is barely active, e.g. an input that hardly
affects the cost).

Methods (``PMPSolver(options, method=...)``):

* ``newton``: Newton on the N·nu equations H_ω(U) = 0, exact Jacobian by AD, a
  diagonal shift when the Jacobian is not positive definite, the fraction-to-boundary
  rule (U stays strictly inside the bounds) and an Armijo backtracking line search on Φ.
  From a cold start (a guess without costates) the barrier weight is decreased
  geometrically, ``gamma_init``, ``gamma_init``·``gamma_factor``, … down to γ; a warm
  start solves at γ directly. Converged: |H_ω| ≤ ``tol``·max(1, ‖∇f‖∞) (scaled with the
  level) plus the barrier term's rounding error, or a Newton step below 1e-12 relative, or
  a predicted decrease of Φ below 1e3·eps·|Φ|. (At an active bound the curvature γ/gap² is
  ~1e10 and the Jacobian's condition ~1e13, so ‖H_ω‖∞ stalls at 1e-3 … 1 while U is
  accurate to ~1e-11: stats["stationarity"] is dominated by those components.)
* ``cgmres``: Ohtsuka's continuation/GMRES, one update per closed-loop step. The residual
  is made to decay along the closed loop, F_t = (1 − ζΔt) F_{t−1} (dF/dt = −ζF sampled
  at the period Δt): from the guess U_s (the controller's previous solution shifted by one
  stage, guess.U) and the current data θ_t = (x̂, P, c), GMRES solves

      F_U(U_s, θ_t) ΔU = −F(U_s, θ_t) + (1 − ζΔt) F_{t−1}        (F_{t−1} shifted alike)

  with forward-difference products (F(U_s + h v) − F(U_s))/h for the model part of F_U
  (the barrier part is diagonal and applied exactly), right-preconditioned by the
  Jacobian's diagonal (the barrier's at U_s plus the model's, kept from the Newton
  initialisation), then U = U_s + ΔU with each component shortened by the
  fraction-to-boundary rule. Parameters (options): ``zeta_dt`` = ζΔt (dimensionless,
  0 < ζΔt ≤ 1; default 1: the update is an inexact Newton step on the current data; the
  solver does not know Δt), ``fd_step`` = h (default 1e-6, the length of the perturbation
  in U), ``krylov_dim`` = k (default 15 GMRES iterations, fixed; with k = N·nu the update
  is Newton's step). The whole update (k + 2 sweeps, GMRES, the outputs) is one CasADi
  function compiled to C (``jit``, default true, when a compiler is at hand), see
  solvers.cgmres. The solver keeps F_{t−1} and the preconditioner between calls, per OCP.
  On the first call (nothing kept, or a guess without costates: the controller's cold
  start or a reset) it runs Newton to convergence. An update is one step by design:
  ``success`` means a finite iterate strictly inside the bounds; the residual it leaves is
  reported in stats["stationarity"].

Objective bounds J_j ≤ δ_j (LO stage 2, (18b)) are handled by an augmented-Lagrangian
outer loop: minimise Φ + Σ_j (max(0, ν_j + ρ(J_j − δ_j))² − ν_j²)/(2ρ) by Newton, then
ν_j ← max(0, ν_j + ρ(J_j − δ_j)), until |max(J_j − δ_j, −ν_j/ρ)| ≤ ``al_tol``·max(1, |δ_j|);
ρ starts at ``al_rho`` and grows ×10 whenever that violation falls by less than 4×.
ν (≥ 0) is the multiplier of J_j ≤ δ_j in L = f + ν(J_j − δ_j), as in result.nu; the
barrier biases it by O(γ) relative to the exactly constrained problem's. Both methods use
Newton here (no continuation of the AL problem), warm-started at γ from a guess with costates.

State bounds: the paper's PMP has input bounds only. An OCP with a finite state bound
(lbx, ubx, or a terminal set; e.g. the path dynamics (39)) is not supported: the solve
returns success=False with status "unsupported: state bounds".

Result multipliers, in the IPOPT backend's convention (L = f + λ_gᵀ (z_{k+1} − h(z_k, u_k))
+ λ_0ᵀ(z_0 − x̂)): lam_dyn = −λ (row k = −λ_k, k = 0 … N); lam_u = the barrier-implied
bound multipliers γ/(ubu − u) − γ/(u − lbu) (> 0 near the upper bound, < 0 near the
lower); lam_z = 0. stats: "stationarity" = ‖H_ω‖∞ at the returned U (γ as solved),
"gamma", and for C/GMRES "gmres_iterations" (k) and "gmres_residual" (‖b − F_U ΔU‖ reached).
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from problems.validate import flag, integer, number, tolerance
from solvers.cgmres import continuation_update
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, Stat, register
from solvers.result import SolveResult


def _unit_interval(key: str, value: Any) -> float:
    value = number(key, value, positive=True)
    if value > 1.0:
        raise ScenarioError(key, f"must be in (0, 1], got {value:g}")
    return value


def _below_one(key: str, value: Any) -> float:
    value = number(key, value, positive=True)
    if value >= 1.0:
        raise ScenarioError(key, f"must be in (0, 1), got {value:g}")
    return value


@dataclass(frozen=True)
class PMPOptions(Options):
    gamma: float = option(1e-4, lambda k, v: number(k, v, positive=True), "barrier weight γ, as in the paper")
    tol: float = option(1e-8, tolerance, "‖H_ω‖∞ ≤ tol·max(1, ‖∇f‖∞) at the start")
    max_iter: int = option(100, lambda k, v: integer(k, v, 1, 100_000), "Newton iterations per barrier level")
    gamma_init: float = option(1.0, lambda k, v: number(k, v, positive=True), "first barrier level from a cold start")
    gamma_factor: float = option(0.1, _below_one, "barrier level decrease, in (0, 1)")
    zeta_dt: float = option(1.0, _unit_interval, "C/GMRES: ζΔt, in (0, 1]")
    fd_step: float = option(1e-6, lambda k, v: number(k, v, positive=True), "C/GMRES: difference step h")
    krylov_dim: int = option(15, lambda k, v: integer(k, v, 1, 1000), "C/GMRES: Krylov dimension")
    jit: bool = option(True, flag, "C/GMRES: compile the update to C (the virtual machine without a compiler)")
    al_rho: float = option(1e-2, lambda k, v: number(k, v, positive=True), "initial AL penalty ρ (×10 on slow progress)")
    al_tol: float = option(1e-9, tolerance, "AL stopping tolerance on the objective bounds")
    al_max_outer: int = option(100, lambda k, v: integer(k, v, 1, 100_000), "AL outer iterations")


FRACTION_TO_BOUNDARY = 0.995  # a step may close at most this fraction of the gap to a bound
ARMIJO = 1e-4
EPS = np.finfo(float).eps
STEP_TOL = 1e-12  # Newton stops when its step is this small relative to max(1, ‖U‖∞)
PUSH = 1e-2  # a guess on or beyond a bound starts this far inside (relative to the bound width)


class PMPSolver:
    """PMP shooting: Newton or C/GMRES on the stationarity conditions (17e)."""

    def __init__(self, name: str, options: PMPOptions, method: str = "newton") -> None:
        if method not in ("newton", "cgmres"):
            raise ScenarioError("solver", f"unknown PMP method {method!r} (known: newton, cgmres)")
        self.method = method
        self.name = name
        self.options = options.as_dict()
        self._cache: dict[tuple, tuple] = {}
        self._previous: dict[tuple, tuple] = {}  # C/GMRES: (F_{t−1}, preconditioner diagonal), per problem

    # -- construction ---------------------------------------------------------------
    def _functions(self, ocp: OCP, bounded: tuple[int, ...]) -> "_Functions":
        key = (id(ocp), bounded)
        if key not in self._cache:
            # The OCP is kept in the entry so that its id is not reused while cached.
            k = self.options["krylov_dim"] if self.method == "cgmres" else 0
            self._cache[key] = (ocp, _Functions(ocp, bounded, k, self.options["jit"]))
        return self._cache[key][1]

    # -- solve ----------------------------------------------------------------------
    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """Solve the barrier PMP conditions (17) of min Σ c_i J_i (s.t. J_j ≤ δ_j) from ``guess``."""
        start = time.perf_counter()
        bounded = tuple(j for j, _ in scal.bounds)
        key = (id(ocp), bounded)
        if key not in self._cache:  # checks of the problem itself, once
            lbx, ubx = ocp.state_bounds()
            if np.any(np.isfinite(lbx)) or np.any(np.isfinite(ubx)):
                return SolveResult.failure(self.name, ocp, guess, "unsupported: state bounds")
            if np.any(ocp.lbu >= ocp.ubu):
                return SolveResult.failure(self.name, ocp, guess, "infeasible input bounds")
        data = [np.asarray(x0, float), np.asarray(P, float), np.asarray(scal.weights, float),
                np.asarray([d for _, d in scal.bounds], float), np.asarray(guess.U, float)]
        if not all(np.all(np.isfinite(a)) for a in data):
            return SolveResult.failure(self.name, ocp, guess, "invalid input: non-finite data")
        fun = self._functions(ocp, bounded)
        theta = _Theta(data[0], data[1].T, data[2], data[3])
        U = fun.push_inside(data[4].T)
        gamma = self.options["gamma"]
        kept = self._previous.pop(key, None)
        stats: dict[str, float] = {}
        continuation = self.method == "cgmres" and not bounded
        if continuation and kept is not None and guess.lam_dyn is not None:
            F_prev, D = kept
            U, F, Phi, Z, Lam, J, res = fun.update(U, theta, F_prev, D, gamma, self.options["zeta_dt"],
                                                   self.options["fd_step"])
            status, iters, ok = "continuation step", 1, True
            stats = {"gmres_iterations": float(self.options["krylov_dim"]), "gmres_residual": res}
        else:
            if bounded:
                U, status, iters, ok = self._augmented_lagrangian(fun, U, theta, guess)
            else:
                U, status, iters, ok = self._newton_homotopy(fun, U, theta, cold=guess.lam_dyn is None)
            if continuation and ok:
                # The preconditioner's model curvature: the diagonal of the Jacobian at this solution
                # less the barrier's, floored, kept per stage and input for the following updates.
                D = np.abs(np.diag(fun.newton(U, theta, gamma)[1]) - fun.barrier_derivatives(U, gamma)[1].ravel(order="F"))
                D = np.maximum(D, 1e-8 * max(1.0, float(np.max(D))))
            F, Phi, Z, Lam, J = fun.residual(U, theta, gamma)
        finite = bool(np.all(np.isfinite(F)) and np.all(np.isfinite(Z)) and np.isfinite(Phi))
        if ok and not (finite and fun.strictly_inside(U)):
            ok, status = False, "non-finite or infeasible iterate"
        if ok and continuation:
            self._previous[key] = (F, D)
        elapsed = time.perf_counter() - start
        stats.update({"stationarity": float(np.max(np.abs(F))) if finite else float("nan"), "gamma": gamma})
        J = J.ravel()
        return SolveResult(
            solver=self.name, status=status, success=ok, Z=Z.T, U=U.T, J=J,
            objective=float(np.dot(scal.weights, J)), iterations=iters, solve_time_s=elapsed,
            lam_dyn=-Lam.T, lam_u=fun.bound_multipliers(U, gamma).T, lam_z=np.zeros_like(Z.T),
            nu=theta.nu.copy(), stats=stats,
        )

    # -- Newton ---------------------------------------------------------------------
    def _newton_homotopy(self, fun: "_Functions", U: np.ndarray, theta: "_Theta", cold: bool) -> tuple:
        """Newton at decreasing barrier levels γ_0 > … > γ from a cold start, at γ alone otherwise."""
        o = self.options
        levels = [o["gamma"]]
        if cold:
            while levels[-1] < o["gamma_init"] * (1 - 1e-9):
                levels.append(levels[-1] / o["gamma_factor"])
            levels = levels[::-1]
        total = 0
        for level in levels:
            U, status, iters, ok = self._newton(fun, U, theta, level)
            total += iters
            if not ok:
                return U, status, total, False
        return U, "converged", total, True

    def _newton(self, fun: "_Functions", U: np.ndarray, theta: "_Theta", gamma: float) -> tuple:
        """Damped Newton on H_ω(U) = 0 with the barrier weight ``gamma``."""
        o = self.options
        F, Jac, Phi = fun.newton(U, theta, gamma)
        scale = max(1.0, float(np.max(np.abs(fun.gradient(U, theta)))))
        tol = o["tol"] * scale * gamma / o["gamma"]
        for it in range(o["max_iter"] + 1):
            if not (np.all(np.isfinite(F)) and np.all(np.isfinite(Jac)) and np.isfinite(Phi)):
                return U, "non-finite evaluation", it, False
            if np.all(np.abs(F) <= tol + fun.rounding(U, gamma)):
                return U, "converged", it, True
            if it == o["max_iter"]:
                break
            d = _descent_direction(Jac, F.ravel(order="F")).reshape(U.shape, order="F")
            slope = float(F.ravel(order="F") @ d.ravel(order="F"))
            # Near an active bound H_ω cannot be computed better than ~λ²·eps·|u|/γ (the gap
            # u − lb ≈ γ/λ loses digits): the iteration also ends when the Newton step is
            # negligible or the decrease it predicts is below the precision of Φ.
            if (np.max(np.abs(d)) <= STEP_TOL * max(1.0, float(np.max(np.abs(U))))
                    or -slope <= 1e3 * EPS * max(1.0, abs(Phi))):
                return U, "converged", it, True
            step = fun.max_step(U, d)
            while True:
                trial = U + step * d
                F_t, Phi_t = fun.merit(trial, theta, gamma)
                if np.isfinite(Phi_t) and Phi_t <= Phi + ARMIJO * step * slope:
                    break
                step *= 0.5
                if step < 1e-14:
                    break
            if step < 1e-14 or Phi - Phi_t <= 10 * EPS * max(1.0, abs(Phi)):
                # Φ cannot decrease any further in floating point: accept if stationary enough.
                ok = bool(np.all(np.abs(F) <= 1e3 * (tol + fun.rounding(U, gamma))))
                return U, "converged" if ok else "line search failed", it, ok
            U = trial
            F, Jac, Phi = fun.newton(U, theta, gamma)
        return U, "maximum iterations", o["max_iter"], False

    # -- augmented Lagrangian (objective bounds) ------------------------------------
    def _augmented_lagrangian(self, fun: "_Functions", U: np.ndarray, theta: "_Theta", guess: Guess) -> tuple:
        """Method of multipliers on J_j ≤ δ_j (18b), ν from the guess (the previous stage-2 solve)."""
        o = self.options
        nu0 = guess.nu if guess.nu is not None and len(guess.nu) == len(theta.delta) else np.zeros(len(theta.delta))
        theta.nu = np.maximum(0.0, np.asarray(nu0, float))
        theta.rho = o["al_rho"]
        total = 0
        cold = guess.lam_dyn is None
        scale = np.maximum(1.0, np.abs(theta.delta))
        previous = np.inf
        for _ in range(o["al_max_outer"]):
            U, status, iters, ok = self._newton_homotopy(fun, U, theta, cold)
            total += iters
            cold = False
            if not ok:
                return U, status, total, False
            g = fun.objectives(U, theta)[list(fun.bounded)] - theta.delta
            violation = float(np.max(np.abs(np.maximum(g, -theta.nu / theta.rho)) / scale))
            theta.nu = np.maximum(0.0, theta.nu + theta.rho * g)
            if violation <= o["al_tol"]:
                return U, "converged", total, True
            if violation > 0.25 * previous:  # too slow: a stiffer penalty
                theta.rho *= 10.0
            previous = violation
        return U, "maximum outer iterations", total, False


class _Theta:
    """The data of one solve: x̂, P (np × N+1), weights c, bounds δ, AL multipliers ν and penalty ρ."""

    def __init__(self, x0: np.ndarray, P: np.ndarray, c: np.ndarray, delta: np.ndarray) -> None:
        self.x0, self.P, self.c, self.delta = x0, P, c, delta
        self.nu = np.zeros(len(delta))
        self.rho = 1.0

    def vector(self) -> np.ndarray:
        """(x̂, vec P, c): the model function's data."""
        return np.concatenate([self.x0, self.P.ravel(order="F"), self.c])

    def args(self, gamma: float) -> list:
        return [self.x0, self.P, self.c, gamma, self.delta, self.nu, self.rho]


class _Functions:
    """The compiled sweeps of one OCP: H_ω(U) and its Jacobian, Φ(U), states, costates."""

    def __init__(self, ocp: OCP, bounded: tuple[int, ...], krylov_dim: int = 0, jit: bool = False) -> None:
        N, nx, nu, n_obj = ocp.N, ocp.nx, ocp.nu, len(ocp.objectives)
        self.bounded = bounded
        self.lbu, self.ubu = np.asarray(ocp.lbu, float), np.asarray(ocp.ubu, float)
        self.has_lb, self.has_ub = np.isfinite(self.lbu), np.isfinite(self.ubu)
        U = ca.SX.sym("U", nu, N)
        x0 = ca.SX.sym("x0", nx)
        P = ca.SX.sym("P", ocp.np_stage, N + 1)
        c = ca.SX.sym("c", n_obj)
        gamma = ca.SX.sym("gamma")
        delta = ca.SX.sym("delta", len(bounded))
        nu_al = ca.SX.sym("nu", len(bounded))
        rho = ca.SX.sym("rho")
        # (17a), (17d)
        Z = [x0]
        for k in range(N):
            Z.append(ocp.dynamics(Z[-1], U[:, k]))
        Zm = ca.horzcat(*Z)
        J = ca.vertcat(*ocp.objective_expressions(Zm, U, P))
        # Objective bounds by the augmented Lagrangian: the weight of J_j becomes
        # c_j + max(0, ν_j + ρ(J_j − δ_j)), a function of U through J_j.
        c_eff = c
        al = 0
        for i, j in enumerate(bounded):
            mult = ca.fmax(0, nu_al[i] + rho * (J[j] - delta[i]))
            c_eff = ca.vertcat(c_eff[:j], c_eff[j] + mult, c_eff[j + 1:])
            al += (mult**2 - nu_al[i] ** 2) / (2 * rho)
        barrier = 0
        for k in range(N):
            barrier += _barrier(U[:, k], self.lbu, self.ubu)
        Phi = ca.dot(c, J) + al - gamma * barrier
        # Costates (17c) and the exact discrete adjoint; stationarity (17e).
        z, u, lam, p, w = ca.SX.sym("z", nx), ca.SX.sym("u", nu), ca.SX.sym("lam", nx), ca.SX.sym("p", ocp.np_stage), ca.SX.sym("c", n_obj)
        # Per-stage weights enter as parameters of one stage function.
        Wk = [ca.SX.sym(f"W{i}", ob.stage_weight.shape[1]) for i, ob in enumerate(ocp.objectives)]
        ell = sum(w[i] * _squares(ob.stage_residual(z, u, p), Wk[i]) for i, ob in enumerate(ocp.objectives))
        H = ell + ca.dot(lam, ocp.dynamics(z, u))
        dH = ca.gradient(H, ca.vertcat(z, u))  # one reverse sweep gives H_z and H_u
        stage = ca.Function("H_grad", [z, u, lam, p, w, *Wk], [dH[:nx], dH[nx:]], {"cse": True})
        E = sum(w[i] * _squares(ob.terminal_residual(z, p), ob.terminal_weight) for i, ob in enumerate(ocp.objectives))
        terminal = ca.Function("E_grad", [z, p, w], [ca.gradient(E, z)], {"cse": True})
        lams = [None] * (N + 1)
        lams[N] = terminal(Z[N], P[:, N], c_eff)
        Hu = [None] * N
        for k in reversed(range(N)):
            gz, gu = stage(Z[k], U[:, k], lams[k + 1], P[:, k], c_eff, *[ob.stage_weight[k] for ob in ocp.objectives])
            lams[k] = gz
            Hu[k] = gu  # the barrier part −γ ∇(b1 + b2) is added below
        F_model = ca.horzcat(*Hu)
        F = F_model - gamma * ca.horzcat(*[ca.gradient(_barrier(U[:, k], self.lbu, self.ubu), U[:, k]) for k in range(N)])
        Lam = ca.horzcat(*lams)
        Fv = ca.vec(F)
        ins = [U, x0, P, c, gamma, delta, nu_al, rho]
        residual = ca.Function("pmp_residual", ins, [F, Phi, Zm, Lam, J], {"cse": True})
        self._residual = _Compiled("pmp_residual", ins, [F, Phi, Zm, Lam, J])
        # (Eliminating common subexpressions of the dense Jacobian costs more to build than it saves.)
        self._newton = _Compiled("pmp_newton", ins, [F, ca.jacobian(Fv, ca.vec(U)), Phi], cse=False)
        self._gradient = _Compiled("pmp_gradient", ins, [ca.gradient(ca.dot(c, J), U)])
        self._objectives = _Compiled("pmp_J", ins, [J])
        if not bounded and krylov_dim:  # C/GMRES: one compiled call per update
            model = ca.Function("pmp_model", [ca.vec(U), ca.vertcat(x0, ca.vec(P), c)], [ca.vec(F_model)], {"cse": True})
            update = continuation_update(model, residual, nu, N, nx, ocp.np_stage, self.lbu, self.ubu,
                                         krylov_dim, FRACTION_TO_BOUNDARY)
            self._update = _Compiled("cgmres_update", update.mx_in(), update.call(update.mx_in()), jit)

    # numeric wrappers, U as (nu, N)
    def residual(self, U: np.ndarray, th: _Theta, gamma: float) -> tuple:
        F, Phi, Z, Lam, J = self._residual(U, *th.args(gamma))
        return F, float(Phi[0, 0]), Z, Lam, J

    def merit(self, U: np.ndarray, th: _Theta, gamma: float) -> tuple[np.ndarray, float]:
        if not self.strictly_inside(U):
            return np.full(U.shape, np.nan), float("nan")
        F, Phi = self.residual(U, th, gamma)[:2]
        return F, Phi

    def newton(self, U: np.ndarray, th: _Theta, gamma: float) -> tuple:
        F, Jac, Phi = self._newton(U, *th.args(gamma))
        return F, Jac, float(Phi[0, 0])

    def gradient(self, U: np.ndarray, th: _Theta) -> np.ndarray:
        return self._gradient(U, *th.args(0.0))[0]

    def objectives(self, U: np.ndarray, th: _Theta) -> np.ndarray:
        return self._objectives(U, *th.args(0.0))[0].ravel()

    def update(self, U: np.ndarray, th: _Theta, F_prev: np.ndarray, D: np.ndarray, gamma: float,
               zeta_dt: float, h: float) -> tuple:
        """One C/GMRES update (solvers.cgmres): (U⁺, F, Φ, Z, Λ, J, GMRES residual)."""
        u, F, Phi, Z, Lam, J, res = self._update(U, th.vector(), F_prev, D, gamma, zeta_dt, h)
        return u.reshape(U.shape, order="F"), F, float(Phi[0, 0]), Z, Lam, J, float(res[0, 0])

    # bounds
    def gaps(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lb = np.where(self.has_lb, self.lbu, -np.inf)[:, None]
        ub = np.where(self.has_ub, self.ubu, np.inf)[:, None]
        return U - lb, ub - U

    def strictly_inside(self, U: np.ndarray) -> bool:
        lo, hi = self.gaps(U)
        return bool(np.all(lo > 0) and np.all(hi > 0))

    def max_step(self, U: np.ndarray, d: np.ndarray, fraction: float = FRACTION_TO_BOUNDARY) -> float:
        """The largest step ≤ 1 along d that closes at most ``fraction`` of every gap to a bound."""
        lo, hi = self.gaps(U)
        with np.errstate(divide="ignore", invalid="ignore"):
            limits = np.concatenate([np.where(d < 0, lo / -d, np.inf).ravel(), np.where(d > 0, hi / d, np.inf).ravel()])
        return float(min(1.0, fraction * np.min(limits, initial=np.inf)))

    def push_inside(self, U: np.ndarray) -> np.ndarray:
        """The guess with entries on or beyond a bound moved strictly inside."""
        width = np.where(self.has_lb & self.has_ub, self.ubu - self.lbu, 1.0)[:, None]
        lo = np.where(self.has_lb, self.lbu, -np.inf)[:, None]
        hi = np.where(self.has_ub, self.ubu, np.inf)[:, None]
        U = U.copy()
        low, high = U <= lo, U >= hi
        U = np.where(low, lo + PUSH * width, U)
        return np.where(high, hi - PUSH * width, U)

    def barrier_derivatives(self, U: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        """−γ ∇(b1 + b2) and its (diagonal) Jacobian γ (1/(u − lb)² + 1/(ub − u)²), infinite bounds adding 0."""
        lo, hi = self.gaps(U)
        return gamma / hi - gamma / lo, gamma / lo**2 + gamma / hi**2

    def rounding(self, U: np.ndarray, gamma: float) -> np.ndarray:
        """The rounding error of H_ω's barrier part, γ·10·eps·|u|/gap² per bound: its attainable accuracy."""
        lo, hi = self.gaps(U)
        with np.errstate(divide="ignore", invalid="ignore"):
            size = 10 * EPS * (np.abs(U) + np.where(self.has_lb, np.abs(self.lbu), 0)[:, None] + np.where(self.has_ub, np.abs(self.ubu), 0)[:, None])
            return gamma * size * (1 / lo**2 + 1 / hi**2)

    def bound_multipliers(self, U: np.ndarray, gamma: float) -> np.ndarray:
        """γ/(ubu − u) − γ/(u − lbu): the barrier's estimate of the bound multipliers (IPOPT's sign)."""
        lo, hi = self.gaps(U)
        with np.errstate(divide="ignore"):
            return gamma / hi - gamma / lo


class _Compiled:
    """A CasADi function called through a preallocated buffer (microseconds instead of tens of them).

    Inputs are passed flat (column-major, as CasADi stores them); outputs come back as dense
    (rows, columns) arrays. With ``jit`` the function is first compiled to C, when a compiler
    is at hand (otherwise CasADi's virtual machine evaluates it).
    """

    def __init__(self, name: str, ins: list, outs: list, jit: bool = False, cse: bool = True) -> None:
        opts = {"cse": cse}
        fun = None
        if jit:
            try:
                # Temporary sources in the system's temporary directory, not the working one.
                jit_options = {"flags": ["-O2"], "directory": tempfile.gettempdir() + os.sep, "cleanup": True}
                fun = ca.Function(name, ins, outs, {**opts, "jit": True, "compiler": "shell", "jit_cleanup": True,
                                                    "jit_options": jit_options})
            except RuntimeError:
                pass
        fun = fun or ca.Function(name, ins, outs, opts)
        self._buffer, self._eval = fun.buffer()
        self._args = [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())]
        self._res = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
        self._shapes = [(fun.size1_out(i), fun.size2_out(i)) for i in range(fun.n_out())]
        self._dense = [fun.sparsity_out(i).is_dense() for i in range(fun.n_out())]
        self._triplets = [fun.sparsity_out(i).get_triplet() for i in range(fun.n_out())]
        for i, a in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buffer.set_res(i, memoryview(r))

    def __call__(self, *args: np.ndarray | float) -> list[np.ndarray]:
        for slot, value in zip(self._args, args):
            slot[:] = np.ravel(value, order="F")
        self._eval()
        out = []
        for res, shape, dense, (rows, cols) in zip(self._res, self._shapes, self._dense, self._triplets):
            if dense:
                out.append(res.reshape(shape, order="F").copy())
            else:
                full = np.zeros(shape)
                full[rows, cols] = res
                out.append(full)
        return out


def _barrier(u: ca.SX, lb: np.ndarray, ub: np.ndarray) -> ca.SX:
    """b1(u) + b2(u) over the finite bounds."""
    terms = [ca.log(u[j] - lb[j]) for j in range(len(lb)) if np.isfinite(lb[j])]
    terms += [ca.log(ub[j] - u[j]) for j in range(len(ub)) if np.isfinite(ub[j])]
    return sum(terms) if terms else ca.SX(0)


def _squares(r: ca.SX, W) -> ca.SX:
    """rᵀ diag(W) r."""
    return ca.dot(W * r, r)


def _descent_direction(Jac: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Solve (Jac + σI) d = −F, σ ≥ 0 the smallest shift (×10 from 1e-8·scale) that makes it positive definite."""
    Jac = 0.5 * (Jac + Jac.T)  # the Hessian of Φ, symmetric up to rounding
    scale = max(1.0, float(np.max(np.abs(np.diag(Jac)))))
    shift = 0.0
    while True:
        try:
            L = np.linalg.cholesky(Jac + shift * np.eye(len(F)))
            break
        except np.linalg.LinAlgError:
            shift = 1e-8 * scale if shift == 0.0 else 10.0 * shift
    return -np.linalg.solve(L.T, np.linalg.solve(L, F))


_PMP_CAPABILITIES = Capabilities(objective_bounds=True, state_bounds=False, multipliers=True, rti=False)
_BARRIER = "solves the log-barrier approximation (17) with γ = 1e-4: objective O(γ) above the exact problem's"
STATS = {"stationarity": Stat("-", "‖H_ω‖∞ at the returned U (γ as solved)"), "gamma": Stat("-", "barrier weight γ")}
register(Backend(
    name="pmp-newton", method="barrier PMP (17): exact discrete adjoint, Newton on H_ω = 0 with a line search",
    options=PMPOptions, factory=lambda name, options: PMPSolver(name, options, "newton"),
    capabilities=_PMP_CAPABILITIES, agreement_tol=1e-3, approximate=_BARRIER, stats=STATS,
))
register(Backend(
    name="pmp-cgmres", method="C/GMRES (Ohtsuka) on the same equations: one continuation update per step",
    options=PMPOptions, factory=lambda name, options: PMPSolver(name, options, "cgmres"),
    capabilities=_PMP_CAPABILITIES, agreement_tol=1e-3,
    approximate=_BARRIER + "; one continuation update per step, not converged",
    stats={**STATS, "gmres_iterations": Stat("-", "Krylov dimension used (fixed)"),
           "gmres_residual": Stat("-", "‖b − F_U ΔU‖ GMRES reached")},
))
