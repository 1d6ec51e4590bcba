"""The compiled sweeps of the PMP backends, one call each: H_ω(U) and its Jacobian, Φ(U), Z, λ.

States by the forward sweep (17a) from z_0 = x̂ (17d); costates by the exact discrete
adjoint of h from λ_N = ∇E(z_N) (17c); stationarity H_ω,k = ∇_u ℓ_k + (∂h/∂u)ᵀ λ_{k+1}
− γ ∇(b1 + b2) (17e). The objective bounds enter through the augmented Lagrangian: the
weight of J_j becomes c_j + max(0, ν_j + ρ(J_j − δ_j)). The functions hold the bounds and
compiled CasADi functions, never the OCP: they are cached per OCP (solvers.compiled.per_ocp).
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np

from problems.ocp import OCP
from solvers.compiled import Compiled
from solvers.pmp.bounds import FRACTION_TO_BOUNDARY, InputBounds
from solvers.pmp.cgmres import continuation_update


def _barrier(u: ca.SX, lb: np.ndarray, ub: np.ndarray) -> ca.SX:
    """b1(u) + b2(u) over the finite bounds."""
    terms = [ca.log(u[j] - lb[j]) for j in range(len(lb)) if np.isfinite(lb[j])]
    terms += [ca.log(ub[j] - u[j]) for j in range(len(ub)) if np.isfinite(ub[j])]
    return sum(terms) if terms else ca.SX(0)


def _squares(r: ca.SX, W) -> ca.SX:
    """rᵀ diag(W) r."""
    return ca.dot(W * r, r)


class Theta:
    """The data of one solve: x̂, P (np × N+1), weights c, bounds δ, AL multipliers ν and penalty ρ."""

    def __init__(self, x0: np.ndarray, P: np.ndarray, c: np.ndarray, delta: np.ndarray) -> None:
        self.x0, self.P, self.c, self.delta = x0, P, c, delta
        self.nu = np.zeros(len(delta))
        self.rho = 1.0
        self.deadline = np.inf  # perf_counter time past which Newton stops with "timeout" (option time_limit)

    def vector(self) -> np.ndarray:
        """(x̂, vec P, c): the model function's data."""
        return np.concatenate([self.x0, self.P.ravel(order="F"), self.c])

    def args(self, gamma: float) -> list:
        return [self.x0, self.P, self.c, gamma, self.delta, self.nu, self.rho]


def _symbols(ocp: OCP, n_bounded: int) -> SimpleNamespace:
    """The inputs of every sweep: U, x̂, P, c, γ, δ, ν, ρ."""
    N, nx, nu, n_obj = ocp.N, ocp.nx, ocp.nu, len(ocp.objectives)
    return SimpleNamespace(U=ca.SX.sym("U", nu, N), x0=ca.SX.sym("x0", nx), P=ca.SX.sym("P", ocp.np_stage, N + 1),
                           c=ca.SX.sym("c", n_obj), gamma=ca.SX.sym("gamma"), delta=ca.SX.sym("delta", n_bounded),
                           nu=ca.SX.sym("nu", n_bounded), rho=ca.SX.sym("rho"))


def _forward(ocp: OCP, bounded: tuple[int, ...], bounds: InputBounds, s: SimpleNamespace) -> tuple:
    """(Z list, J, c_eff, Φ): the states (17a), (17d), the objectives, the AL weights and the barrier objective."""
    Z = [s.x0]
    for k in range(ocp.N):
        Z.append(ocp.dynamics(Z[-1], s.U[:, k]))
    J = ca.vertcat(*ocp.objective_expressions(ca.horzcat(*Z), s.U, s.P))
    # Objective bounds by the augmented Lagrangian: the weight of J_j becomes
    # c_j + max(0, ν_j + ρ(J_j − δ_j)), a function of U through J_j.
    c_eff = s.c
    al = 0
    for i, j in enumerate(bounded):
        g = J[j] - s.delta[i]
        mult = ca.fmax(0, s.nu[i] + s.rho * g)
        c_eff = ca.vertcat(c_eff[:j], c_eff[j] + mult, c_eff[j + 1:])
        # (mult² − ν²)/(2ρ), written without the difference of two ν²/(2ρ)-sized numbers: with ν ~ 3e4 and
        # ρ = 1e-2 (LO closed loops once J1* is small) that difference loses ~1e-5 absolute, more than the
        # decrease a Newton step predicts near the solution, and the line search failed on rounding.
        al += ca.if_else(s.nu[i] + s.rho * g >= 0, g * (s.nu[i] + 0.5 * s.rho * g), -s.nu[i] ** 2 / (2 * s.rho))
    barrier = 0
    for k in range(ocp.N):
        barrier += _barrier(s.U[:, k], bounds.lbu, bounds.ubu)
    return Z, J, c_eff, ca.dot(s.c, J) + al - s.gamma * barrier


def _adjoint(ocp: OCP, Z: list, s: SimpleNamespace, c_eff: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(∇_u ℓ_k + (∂h/∂u)ᵀ λ_{k+1} per column, Λ): costates (17c) by the exact discrete adjoint of h."""
    N, nx, nu, n_obj = ocp.N, ocp.nx, ocp.nu, len(ocp.objectives)
    z, u, lam, p, w = (ca.SX.sym("z", nx), ca.SX.sym("u", nu), ca.SX.sym("lam", nx), ca.SX.sym("p", ocp.np_stage),
                       ca.SX.sym("c", n_obj))
    # Per-stage weights enter as parameters of one stage function.
    Wk = [ca.SX.sym(f"W{i}", ob.stage_weight.shape[1]) for i, ob in enumerate(ocp.objectives)]
    ell = sum(w[i] * _squares(ob.stage_residual(z, u, p), Wk[i]) for i, ob in enumerate(ocp.objectives))
    H = ell + ca.dot(lam, ocp.dynamics(z, u))
    dH = ca.gradient(H, ca.vertcat(z, u))  # one reverse sweep gives H_z and H_u
    stage = ca.Function("H_grad", [z, u, lam, p, w, *Wk], [dH[:nx], dH[nx:]], {"cse": True})
    E = sum(w[i] * _squares(ob.terminal_residual(z, p), ob.terminal_weight) for i, ob in enumerate(ocp.objectives))
    terminal = ca.Function("E_grad", [z, p, w], [ca.gradient(E, z)], {"cse": True})
    lams = [None] * (N + 1)
    lams[N] = terminal(Z[N], s.P[:, N], c_eff)
    Hu = [None] * N
    for k in reversed(range(N)):
        gz, gu = stage(Z[k], s.U[:, k], lams[k + 1], s.P[:, k], c_eff, *[ob.stage_weight[k] for ob in ocp.objectives])
        lams[k] = gz
        Hu[k] = gu  # the barrier part −γ ∇(b1 + b2) is added by the caller
    return ca.horzcat(*Hu), ca.horzcat(*lams)


class Functions(InputBounds):
    """The compiled sweeps of one OCP: H_ω(U) and its Jacobian, Φ(U), states, costates."""

    def __init__(self, ocp: OCP, bounded: tuple[int, ...], krylov_dim: int = 0, jit: bool = False) -> None:
        super().__init__(ocp.lbu, ocp.ubu)
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        self.bounded = bounded
        s = _symbols(ocp, len(bounded))
        Z, J, c_eff, Phi = _forward(ocp, bounded, self, s)
        F_model, Lam = _adjoint(ocp, Z, s, c_eff)
        U, Zm = s.U, ca.horzcat(*Z)
        F = F_model - s.gamma * ca.horzcat(*[ca.gradient(_barrier(U[:, k], self.lbu, self.ubu), U[:, k])
                                             for k in range(N)])
        ins = [U, s.x0, s.P, s.c, s.gamma, s.delta, s.nu, s.rho]
        self._residual = Compiled("pmp_residual", ins, [F, Phi, Zm, Lam, J])
        # (Eliminating common subexpressions of the dense Jacobian costs more to build than it saves.)
        self._newton = Compiled("pmp_newton", ins, [F, ca.jacobian(ca.vec(F), ca.vec(U)), Phi], cse=False)
        self._gradient = Compiled("pmp_gradient", ins, [ca.gradient(ca.dot(s.c, J), U)])
        self._objectives = Compiled("pmp_J", ins, [J])
        if not bounded and krylov_dim:  # C/GMRES: one compiled call per update
            residual = ca.Function("pmp_residual", ins, [F, Phi, Zm, Lam, J], {"cse": True})
            model = ca.Function("pmp_model", [ca.vec(U), ca.vertcat(s.x0, ca.vec(s.P), s.c)], [ca.vec(F_model)],
                                {"cse": True})
            update = continuation_update(model, residual, nu, N, nx, ocp.np_stage, self.lbu, self.ubu,
                                         krylov_dim, FRACTION_TO_BOUNDARY)
            # Compiled to C once, then loaded from the on-disk cache (by the function's hash).
            self._update = Compiled("pmp_cgmres_update", update.mx_in(), update.call(update.mx_in()), jit=jit)

    # numeric wrappers, U as (nu, N)
    def residual(self, U: np.ndarray, th: Theta, gamma: float) -> tuple:
        F, Phi, Z, Lam, J = self._residual(U, *th.args(gamma))
        return F, float(Phi[0, 0]), Z, Lam, J

    def merit(self, U: np.ndarray, th: Theta, gamma: float) -> tuple[np.ndarray, float]:
        if not self.strictly_inside(U):
            return np.full(U.shape, np.nan), float("nan")
        F, Phi = self.residual(U, th, gamma)[:2]
        return F, Phi

    def newton(self, U: np.ndarray, th: Theta, gamma: float) -> tuple:
        F, Jac, Phi = self._newton(U, *th.args(gamma))
        return F, Jac, float(Phi[0, 0])

    def gradient(self, U: np.ndarray, th: Theta) -> np.ndarray:
        return self._gradient(U, *th.args(0.0))[0]

    def objectives(self, U: np.ndarray, th: Theta) -> np.ndarray:
        return self._objectives(U, *th.args(0.0))[0].ravel()

    def update(self, U: np.ndarray, th: Theta, F_prev: np.ndarray, D: np.ndarray, gamma: float,
               zeta_dt: float, h: float) -> tuple:
        """One C/GMRES update (solvers.pmp.cgmres): (U⁺, F, Φ, Z, Λ, J, GMRES residual)."""
        u, F, Phi, Z, Lam, J, res = self._update(U, th.vector(), F_prev, D, gamma, zeta_dt, h)
        return u.reshape(U.shape, order="F"), F, float(Phi[0, 0]), Z, Lam, J, float(res[0, 0])
