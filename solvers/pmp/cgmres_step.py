"""One C/GMRES continuation update (Ohtsuka) as a single CasADi function, built from the OCP contract.

Inputs (u, x̂, P, c, F_{t−1}, D, (γ, ζΔt, h, ρ_x), μ): u = vec U the guess (the previous solution shifted by
one stage), θ = (x̂, P, c) the current data, F_{t−1} the previous residual, D the kept model
curvature (a diagonal), γ the barrier weight, ζΔt the continuation gain times the period, h the
difference step, ρ_x, μ the state equalities' penalty and multipliers (the scalars in one vector: one
input to copy rather than four). With the stationarity residual (17e)

    F(u) = F_model(u) − γ ∇(b1 + b2)(u),   F_model = ∇_u (Σ_i c_i J_i + the state bounds' terms) by the
                                           sweeps (17a), (17c), (17d),

the state bounds' terms (solvers.pmp.states: log-barriers on z_k, the AL of the terminal set) being
part of the model (their curvature is in D and in the difference products, as the costs' is),

GMRES(k) solves

    F_U(u) Δu = −F(u) + (1 − ζΔt) shift(F_{t−1})

with the barrier part of F_U (diagonal) applied exactly and the model part by forward differences
(F_model(u + h w) − F_model(u))/h along unit-norm w, right-preconditioned by the diagonal
M = D + γ (1/(u − lb)² + 1/(ub − u)²). Arnoldi uses classical Gram-Schmidt applied twice, the small
least-squares problem Givens rotations, and the iteration count k is fixed (a breakdown leaves zero
columns, which change nothing). Each component of Δu is shortened by the fraction-to-boundary rule,
u⁺ = u + Δu, and the residual, Φ, states, costates, objectives, ‖F‖∞ and the barrier-implied bound
multipliers are evaluated at u⁺ in the same call, with the checks the solver makes of a step (CHECKS):
whether its data are finite and its guess strictly inside the input bounds, whether the outputs are
finite and u⁺ and its states strictly inside their bounds. A step is then k + 2 sweeps and O(n k²)
vector work, n = N·nu, and Python does none of it.
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np

from problems.ocp import OCP
from solvers.pmp.states import StateBounds, state_terms

TINY = 1e-300  # a norm floor that keeps a breakdown (a zero vector) from dividing by zero
BIG = 1e300  # the "gap" of an infinite bound in the fraction-to-boundary clip

OUTPUTS = ("u_next", "F", "Phi", "Z", "Lam", "J", "gmres_residual", "stationarity", "lam_u", "checks")
# The entries of the output "checks", each 1 or 0: x̂, P, c and the guess u finite; u strictly inside the input bounds;
# F, Φ and Z at u⁺ finite; u⁺ strictly inside the input bounds; Z strictly inside the state bounds' inequalities.
CHECKS = ("data_finite", "guess_inside", "finite", "inside", "states_inside")


def _stage_gradient(ocp: OCP) -> ca.Function:
    """(z, u, λ_{k+1}, p, c, W_1 … W_m) → (H_z, H_u) of H = Σ_i c_i r_iᵀ diag(W_i) r_i + λᵀ h(z, u)."""
    nx, nu, n_obj = ocp.nx, ocp.nu, len(ocp.objectives)
    z, u, lam = ca.SX.sym("z", nx), ca.SX.sym("u", nu), ca.SX.sym("lam", nx)
    p, c = ca.SX.sym("p", ocp.np_stage), ca.SX.sym("c", n_obj)
    W = [ca.SX.sym(f"W{i}", ob.stage_weight.shape[1]) for i, ob in enumerate(ocp.objectives)]
    ell = 0
    for i, ob in enumerate(ocp.objectives):
        r = ob.stage_residual(z, u, p)
        ell += c[i] * ca.dot(W[i] * r, r)
    dH = ca.gradient(ell + ca.dot(lam, ocp.dynamics(z, u)), ca.vertcat(z, u))  # one reverse sweep: H_z and H_u
    return ca.Function("H_grad", [z, u, lam, p, c, *W], [dH[:nx], dH[nx:]])


def _terminal_gradient(ocp: OCP) -> ca.Function:
    """(z_N, p_N, c) → ∇E(z_N) = λ_N (17c)."""
    z, p, c = ca.SX.sym("z", ocp.nx), ca.SX.sym("p", ocp.np_stage), ca.SX.sym("c", len(ocp.objectives))
    E = 0
    for i, ob in enumerate(ocp.objectives):
        r = ob.terminal_residual(z, p)
        E += c[i] * ca.dot(ob.terminal_weight * r, r)
    return ca.Function("E_grad", [z, p, c], [ca.gradient(E, z)])


def sweeps(ocp: OCP, states: StateBounds | None = None) -> tuple[ca.Function, ca.Function]:
    """(model, full): (vec U, x̂, P, c) → vec F_model, and → (vec F_model, Z, Λ, J).

    The forward sweep (17a), (17d) and the exact discrete adjoint (17c): F_model = ∇_u Σ_i c_i J_i,
    stage by stage ∇_u ℓ_k + (∂h/∂u)ᵀ λ_{k+1}, is H_ω (17e) without the barrier term. The difference
    products need F_model alone (a called function evaluates all its outputs, and J costs a third
    of a sweep more). With ``states``, both take (γ, μ, ρ_x) after c, the state bounds' terms at
    z_k add their gradients to λ_k (solvers.pmp.states.state_terms), and ``full`` also returns
    their sum in Φ.
    """
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    u = ca.SX.sym("u", nu * N)
    x0, P, c = ca.SX.sym("x0", nx), ca.SX.sym("P", ocp.np_stage, N + 1), ca.SX.sym("c", len(ocp.objectives))
    gamma, mu, rho = ca.SX.sym("gamma"), ca.SX.sym("mu", nx, N), ca.SX.sym("rho_x")
    U = ca.reshape(u, nu, N)
    Z = [x0]
    for k in range(N):
        Z.append(ocp.dynamics(Z[-1], U[:, k]))
    Zm = ca.horzcat(*Z)
    J = ca.vertcat(*ocp.objective_expressions(Zm, U, P))
    stage, terminal = _stage_gradient(ocp), _terminal_gradient(ocp)
    terms = state_terms(states) if states is not None else [None] * (N + 1)
    Phi_x = ca.SX(0)

    def bounded(k: int, lam: ca.SX) -> ca.SX:  # z_k's bounds (k ≥ 1): their gradient in λ_k
        nonlocal Phi_x
        if terms[k] is None:
            return lam
        value, grad = terms[k](Z[k], gamma, 0, mu[:, k - 1], rho)  # never relaxed
        Phi_x += value
        return lam + grad

    lams = [None] * (N + 1)
    lams[N] = bounded(N, terminal(Z[N], P[:, N], c))
    Hu = [None] * N
    for k in reversed(range(N)):
        gz, Hu[k] = stage(Z[k], U[:, k], lams[k + 1], P[:, k], c, *[ob.stage_weight[k] for ob in ocp.objectives])
        lams[k] = gz if k == 0 else bounded(k, gz)
    ins, names = [u, x0, P, c], ["u", "x0", "P", "c"]
    outs, out_names = [ca.vertcat(*Hu), Zm, ca.horzcat(*lams), J], ["F_model", "Z", "Lam", "J"]
    if states is not None:
        ins, names = ins + [gamma, mu, rho], names + ["gamma", "mu", "rho_x"]
        outs, out_names = outs + [Phi_x], out_names + ["Phi_states"]
    return (ca.Function("pmp_model", ins, outs[:1], names, out_names[:1], {"cse": True}),
            ca.Function("pmp_sweeps", ins, outs, names, out_names, {"cse": True}))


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
    """(y, |g_k|): min ‖β e1 − H y‖ by Givens rotations and back substitution; |g_k| the residual norm."""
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


def _gaps(u: ca.MX, lbu: np.ndarray, ubu: np.ndarray) -> tuple[ca.MX, ca.MX, np.ndarray, np.ndarray]:
    """(u − lb, ub − u, has_lb, has_ub) for u = vec U: 1 as the gap of an infinite bound, masked out by has_*."""
    N = u.numel() // len(lbu)
    has_lb, has_ub = np.tile(np.isfinite(lbu), N).astype(float), np.tile(np.isfinite(ubu), N).astype(float)
    lb0, ub0 = np.where(has_lb > 0, np.tile(lbu, N), 0.0), np.where(has_ub > 0, np.tile(ubu, N), 0.0)
    return has_lb * (u - lb0) + (1 - has_lb), has_ub * (ub0 - u) + (1 - has_ub), has_lb, has_ub


def gmres_update(F_model: Callable[[ca.MX], ca.MX], u: ca.MX, F_prev: ca.MX, D: ca.MX, gamma: ca.MX,
                 zeta_dt: ca.MX, h: ca.MX, lbu: np.ndarray, ubu: np.ndarray, k: int,
                 fraction: float) -> tuple[ca.MX, ca.MX]:
    """(u⁺, ‖GMRES residual‖): the update of u (module docstring) for the model residual ``F_model``.

    ``fraction``: the fraction-to-boundary rule's share of a gap that a component may close.
    """
    n, nu = u.numel(), len(lbu)
    lo, hi, has_lb, has_ub = _gaps(u, lbu, ubu)
    grad_b = gamma * (has_ub / hi - has_lb / lo)  # −γ ∇(b1 + b2)
    curv_b = gamma * (has_lb / lo**2 + has_ub / hi**2)
    Fm0 = F_model(u)
    b = -(Fm0 + grad_b) + (1 - zeta_dt) * ca.vertcat(F_prev[nu:], F_prev[n - nu:])
    M = D + curv_b

    def jvp(v: ca.MX) -> ca.MX:
        w = v / M
        size = ca.fmax(ca.norm_2(w), TINY)
        return (F_model(u + (h / size) * w) - Fm0) * (size / h) + curv_b * w

    V, H, beta = _arnoldi(jvp, b, k)
    y, res = _least_squares(H, beta, k)
    du = ca.mtimes(ca.horzcat(*V[:k]), ca.vertcat(*y)) / M
    du = ca.fmin(ca.fmax(du, -(has_lb * fraction * lo + (1 - has_lb) * BIG)),
                 has_ub * fraction * hi + (1 - has_ub) * BIG)
    return u + du, res


def _all(flags: list) -> ca.MX:
    """1 where every entry of the 0/1 vectors is 1 (none: 1), else 0.

    By their sum, exact for 0/1 entries: mmin's fmin calls (not inlined) cost ~6 µs per update on paper-ws.
    """
    flags = [f for f in flags if f.numel() > 0]
    return sum(ca.sum1(f) for f in flags) == sum(f.numel() for f in flags) if flags else ca.MX(1)


def _finite(v: ca.MX) -> ca.MX:
    """1 per finite entry of v, 0 per ±∞ or NaN (the comparison is false for NaN; no -ffast-math here)."""
    return ca.fabs(v) <= np.finfo(float).max


def _extended(lbu: np.ndarray, ubu: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """(lb, ub) of vec U with ±∞ for the infinite bounds, as InputBounds keeps them for its numeric checks."""
    return (np.tile(np.where(np.isfinite(lbu), lbu, -np.inf), N), np.tile(np.where(np.isfinite(ubu), ubu, np.inf), N))


def _states_inside(Z: ca.MX, states: StateBounds) -> list:
    """z_k − lb > 0 and ub − z_k > 0 on the inequalities' finite sides (StateBounds.inside, δ = 0)."""
    z, nx = ca.vec(Z), states.lb.shape[1]

    def entries(has: np.ndarray) -> tuple[ca.MX, np.ndarray]:  # z_k(j) where has[k − 1, j], and those (k − 1, j)
        rows, cols = np.nonzero(has)
        return z[[int(i) for i in (rows + 1) * nx + cols]], (rows, cols)

    out = []
    if np.any(states.has_lb):
        z_lb, at = entries(states.has_lb)
        out.append(z_lb - states.lb[at] > 0)
    if np.any(states.has_ub):
        z_ub, at = entries(states.has_ub)
        out.append(states.ub[at] - z_ub > 0)
    return out


def continuation_update(ocp: OCP, k: int, fraction: float) -> ca.Function:
    """(u, x̂, P, c, F_prev, D, (γ, ζΔt, h, ρ_x), μ) → OUTPUTS at u⁺: the whole C/GMRES(k) update (module docstring).

    ``fraction``: the fraction-to-boundary rule's share of a gap that a component may close.
    """
    N, nu = ocp.N, ocp.nu
    n = nu * N
    states = StateBounds(ocp)
    model, full = sweeps(ocp, states)
    u = ca.MX.sym("u", n)
    x0, P, c = ca.MX.sym("x0", ocp.nx), ca.MX.sym("P", ocp.np_stage, N + 1), ca.MX.sym("c", len(ocp.objectives))
    F_prev, D = ca.MX.sym("F_prev", n), ca.MX.sym("D", n)
    scalars = ca.MX.sym("scalars", 4)
    gamma, zeta_dt, h, rho = (scalars[i] for i in range(4))
    mu = ca.MX.sym("mu", ocp.nx, N)
    lbu, ubu = np.asarray(ocp.lbu, float), np.asarray(ocp.ubu, float)
    u_new, res = gmres_update(lambda v: model(v, x0, P, c, gamma, mu, rho), u, F_prev, D, gamma, zeta_dt, h, lbu, ubu,
                              k, fraction)
    Fm, Z, Lam, J, Phi_x = full(u_new, x0, P, c, gamma, mu, rho)
    lo, hi, has_lb, has_ub = _gaps(u_new, lbu, ubu)
    F = Fm + gamma * (has_ub / hi - has_lb / lo)  # −γ ∇(b1 + b2) at u⁺
    Phi = ca.dot(c, J) - gamma * ca.sum1(has_lb * ca.log(lo) + has_ub * ca.log(hi)) + Phi_x
    lb, ub = _extended(lbu, ubu, N)
    # The bound multipliers as InputBounds.bound_multipliers computes them, to the digit (IPOPT's sign).
    lam_u = gamma / (ub - u_new) - gamma / (u_new - lb)
    # in the order of CHECKS; strictly inside as InputBounds.strictly_inside (±∞ and NaN are not)
    checks = [_all([_finite(ca.vertcat(u, x0, ca.vec(P), c))]), _all([u > lb, u < ub]),
              _all([_finite(ca.vertcat(Phi, F, ca.vec(Z)))]), _all([u_new > lb, u_new < ub]),
              _all(_states_inside(Z, states))]
    return ca.Function("cgmres_update", [u, x0, P, c, F_prev, D, scalars, mu],
                       [u_new, F, Phi, Z, Lam, J, res, ca.norm_inf(F), lam_u, ca.vertcat(*checks)],
                       ["u", "x0", "P", "c", "F_prev", "D", "scalars", "mu"], list(OUTPUTS))
