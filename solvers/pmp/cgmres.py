"""One C/GMRES continuation update (Ohtsuka) as a single compiled CasADi function.

Given the shifted previous solution u (vec U), the data θ = (x̂, vec P, c), the previous
residual F_{t−1} and the kept model curvature D, the update solves by GMRES(k)

    F_U(u) Δu = −F(u) + (1 − ζΔt) shift(F_{t−1})

with F = F_model − γ ∇(b1 + b2): the barrier part of F_U is diagonal and applied exactly,
the model part by forward differences (F_model(u + h w) − F_model(u))/h on unit-norm w.
Right preconditioning by M = max(|D|, floor) + γ (1/(u − lb)² + 1/(ub − u)²) (a diagonal).
Arnoldi with classical Gram-Schmidt applied twice, the small least-squares problem by
Givens rotations, a fixed number k of iterations (a breakdown leaves zero columns, which
change nothing). Each component of Δu is then shortened by the fraction-to-boundary rule,
and the full residual, states, costates and objectives are evaluated at the new u, all in
the same call: Python does no per-iteration work. The backend compiles it to C once
(solvers.compiled.Compiled with jit, cached on disk by the function's hash).
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np

TINY = 1e-300
BIG = 1e300


def _arnoldi(jvp: Callable[[ca.MX], ca.MX], b: ca.MX, k: int) -> tuple[list, list, ca.MX]:
    """(V, H, β): k Arnoldi steps from b, classical Gram-Schmidt applied twice; H[i][j] (k+1 × k)."""
    beta = ca.norm_2(b)
    V = [b / ca.fmax(beta, TINY)]
    H = [[0] * k for _ in range(k + 1)]
    for j in range(k):
        w = jvp(V[j])
        Vm = ca.horzcat(*V)
        c1 = ca.mtimes(Vm.T, w)
        w = w - ca.mtimes(Vm, c1)
        c2 = ca.mtimes(Vm.T, w)
        w = w - ca.mtimes(Vm, c2)
        col = c1 + c2
        for i in range(j + 1):
            H[i][j] = col[i]
        H[j + 1][j] = ca.norm_2(w)
        V.append(w / ca.fmax(H[j + 1][j], TINY))
    return V, H, beta


def _least_squares(H: list, beta: ca.MX, k: int) -> tuple[list, ca.MX]:
    """(y, |g_k|): min ‖β e1 − H y‖ by Givens rotations, then back substitution; |g_k| the residual norm."""
    g = [beta] + [0] * k
    R = [row[:] for row in H]
    rotations = []
    for j in range(k):
        for i, (c, s) in enumerate(rotations):
            R[i][j], R[i + 1][j] = c * R[i][j] + s * R[i + 1][j], -s * R[i][j] + c * R[i + 1][j]
        r = ca.sqrt(R[j][j] ** 2 + R[j + 1][j] ** 2)
        c = ca.if_else(r > 0, R[j][j] / ca.fmax(r, TINY), 1)
        s = ca.if_else(r > 0, R[j + 1][j] / ca.fmax(r, TINY), 0)
        rotations.append((c, s))
        R[j][j], R[j + 1][j] = r, 0
        g[j], g[j + 1] = c * g[j], -s * g[j]
    y = [0] * k
    for j in reversed(range(k)):
        acc = g[j] - sum(R[j][i] * y[i] for i in range(j + 1, k))
        y[j] = ca.if_else(ca.fabs(R[j][j]) > 0, acc / ca.if_else(ca.fabs(R[j][j]) > 0, R[j][j], 1), 0)
    return y, ca.fabs(g[k])


def continuation_update(model: ca.Function, residual: ca.Function, nu: int, N: int, nx: int, n_p: int,
                        lbu: np.ndarray, ubu: np.ndarray, k: int, fraction: float) -> ca.Function:
    """(u, θ, F_prev, D, γ, ζΔt, h) → (u⁺, F, Φ, Z, Λ, J, ‖GMRES residual‖) at u⁺.

    ``model``: (vec U, θ) → vec F_model; ``residual``: the backend's (U, x̂, P, c, γ, δ, ν, ρ) → (F, Φ, Z, Λ, J).
    """
    n = nu * N
    u = ca.MX.sym("u", n)
    theta = ca.MX.sym("theta", model.size1_in(1))
    F_prev = ca.MX.sym("F_prev", n)
    D = ca.MX.sym("D", n)
    gamma, zeta_dt, h = ca.MX.sym("gamma"), ca.MX.sym("zeta_dt"), ca.MX.sym("h")
    has_lb, has_ub = np.tile(np.isfinite(lbu), N).astype(float), np.tile(np.isfinite(ubu), N).astype(float)
    lb0, ub0 = np.where(has_lb > 0, np.tile(lbu, N), 0.0), np.where(has_ub > 0, np.tile(ubu, N), 0.0)
    # Gaps to the finite bounds; 1 where a bound is infinite (masked out below).
    lo = has_lb * (u - lb0) + (1 - has_lb)
    hi = has_ub * (ub0 - u) + (1 - has_ub)
    grad_b = gamma * (has_ub / hi - has_lb / lo)
    curv_b = gamma * (has_lb / lo**2 + has_ub / hi**2)
    Fm0 = model(u, theta)
    b = -(Fm0 + grad_b) + (1 - zeta_dt) * ca.vertcat(F_prev[nu:], F_prev[n - nu:])
    M = D + curv_b

    def jvp(v: ca.MX) -> ca.MX:
        w = v / M
        size = ca.fmax(ca.norm_2(w), TINY)
        return (model(u + (h / size) * w, theta) - Fm0) * (size / h) + curv_b * w

    V, H, beta = _arnoldi(jvp, b, k)
    y, res = _least_squares(H, beta, k)
    du = ca.mtimes(ca.horzcat(*V[:k]), ca.vertcat(*y)) / M
    du = ca.fmin(ca.fmax(du, -(has_lb * fraction * lo + (1 - has_lb) * BIG)), has_ub * fraction * hi + (1 - has_ub) * BIG)
    u_new = u + du
    x0 = theta[:nx]
    P = ca.reshape(theta[nx:nx + n_p * (N + 1)], n_p, N + 1)
    c = theta[nx + n_p * (N + 1):]
    n_b = residual.size1_in(5)
    F, Phi, Z, Lam, J = residual(ca.reshape(u_new, nu, N), x0, P, c, gamma, ca.DM.zeros(n_b), ca.DM.zeros(n_b), 1.0)
    return ca.Function("cgmres_update", [u, theta, F_prev, D, gamma, zeta_dt, h], [u_new, F, Phi, Z, Lam, J, res])
