"""The compiled sweeps of the PMP backends, one call each: H_ω(U), Φ(U), Z, λ, and the stage blocks of Φ's Hessian.

States by the forward sweep (17a) from z_0 = x̂ (17d); costates by the exact discrete
adjoint of h from λ_N = ∇E(z_N) (17c); stationarity H_ω,k = ∇_u ℓ_k + (∂h/∂u)ᵀ λ_{k+1}
− γ ∇(b1 + b2) (17e). The objective bounds enter through the augmented Lagrangian: the
weight of J_j becomes c_j + max(0, ν_j + ρ(J_j − δ_j)). State bounds (solvers.pmp.states) are
terms of ℓ_k and E at z_k, k = 1 … N: the costates take their gradients, H_zz,k and E_zz their
curvature. The functions hold the bounds and compiled CasADi functions, never the OCP: they are
cached per OCP (solvers.compiled.per_ocp).
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np

from problems.ocp import OCP
from solvers.compiled import Compiled
from solvers.pmp.bounds import InputBounds
from solvers.pmp.riccati import PIVOT_FLOOR, SHIFT, StageBlocks, hessian_diagonal, riccati_solve
from solvers.pmp.states import StateBounds, state_terms


def _barrier(u: ca.SX, lb: np.ndarray, ub: np.ndarray) -> ca.SX:
    """b1(u) + b2(u) over the finite bounds."""
    terms = [ca.log(u[j] - lb[j]) for j in range(len(lb)) if np.isfinite(lb[j])]
    terms += [ca.log(ub[j] - u[j]) for j in range(len(ub)) if np.isfinite(ub[j])]
    return sum(terms) if terms else ca.SX(0)


def _squares(r: ca.SX, W) -> ca.SX:
    """rᵀ diag(W) r."""
    return ca.dot(W * r, r)


class Theta:
    """The data of one solve: x̂, P (np × N+1), weights c, bounds δ, AL multipliers ν and penalty ρ;
    the state equalities' multipliers μ (nx × N, z_1 … z_N) and penalty ρ_x, the state barrier's relaxation δ."""

    def __init__(self, x0: np.ndarray, P: np.ndarray, c: np.ndarray, delta: np.ndarray) -> None:
        self.x0, self.P, self.c, self.delta = x0, P, c, delta
        self.nu = np.zeros(len(delta))
        self.rho = 1.0
        self.mu = np.zeros((len(x0), P.shape[1] - 1))
        self.rho_x = 1.0
        self.relax = 0.0
        self.kkt = True  # the KKT step on the state equalities (Functions.kkt_active): warm starts
        self.deadline = np.inf  # perf_counter time past which Newton stops with "timeout" (option time_limit)

    def args(self, gamma: float) -> list:
        return [self.x0, self.P, self.c, gamma, self.delta, self.nu, self.rho, self.mu, self.rho_x, self.relax]


def _symbols(ocp: OCP, n_bounded: int) -> SimpleNamespace:
    """The inputs of every sweep: U, x̂, P, c, γ, δ, ν, ρ, μ, ρ_x and the state barrier's relaxation."""
    N, nx, nu, n_obj = ocp.N, ocp.nx, ocp.nu, len(ocp.objectives)
    return SimpleNamespace(U=ca.SX.sym("U", nu, N), x0=ca.SX.sym("x0", nx), P=ca.SX.sym("P", ocp.np_stage, N + 1),
                           c=ca.SX.sym("c", n_obj), gamma=ca.SX.sym("gamma"), delta=ca.SX.sym("delta", n_bounded),
                           nu=ca.SX.sym("nu", n_bounded), rho=ca.SX.sym("rho"), mu=ca.SX.sym("mu", nx, N),
                           rho_x=ca.SX.sym("rho_x"), relax=ca.SX.sym("relax"))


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
    Phi = ca.dot(s.c, J) + al - s.gamma * barrier
    for k, term in enumerate(state_terms(bounds.states)):  # the state bounds' terms of ℓ_k and E
        if term is not None:
            Phi += term(Z[k], s.gamma, s.relax, s.mu[:, k - 1], s.rho_x)[0]
    return Z, J, c_eff, Phi


def _stage(ocp: OCP) -> SimpleNamespace:
    """One stage's symbols (z, u, λ_{k+1}, p, c, W_i,k) with ℓ_k, the Hamiltonian ℓ_k + λᵀh (no barrier), and E."""
    nx, nu, n_obj = ocp.nx, ocp.nu, len(ocp.objectives)
    s = SimpleNamespace(z=ca.SX.sym("z", nx), u=ca.SX.sym("u", nu), lam=ca.SX.sym("lam", nx),
                        p=ca.SX.sym("p", ocp.np_stage), w=ca.SX.sym("c", n_obj))
    # Per-stage weights enter as parameters of one stage function.
    s.W = [ca.SX.sym(f"W{i}", ob.stage_weight.shape[1]) for i, ob in enumerate(ocp.objectives)]
    ell = sum(s.w[i] * _squares(ob.stage_residual(s.z, s.u, s.p), s.W[i]) for i, ob in enumerate(ocp.objectives))
    s.h = ocp.dynamics(s.z, s.u)
    s.H = ell + ca.dot(s.lam, s.h)
    s.E = sum(s.w[i] * _squares(ob.terminal_residual(s.z, s.p), ob.terminal_weight)
              for i, ob in enumerate(ocp.objectives))
    # The Gauss-Newton Hessians: 2 Σ_i c_i (∂r_i)ᵀ diag(W_i) ∂r_i, positive semidefinite for c, W ≥ 0.
    w = ca.vertcat(s.z, s.u)
    s.G = sum(2 * s.w[i] * _gram(ca.jacobian(ob.stage_residual(s.z, s.u, s.p), w), s.W[i])
              for i, ob in enumerate(ocp.objectives))
    s.GN = sum(2 * s.w[i] * _gram(ca.jacobian(ob.terminal_residual(s.z, s.p), s.z), ob.terminal_weight)
               for i, ob in enumerate(ocp.objectives))
    return s


def _gram(Jr: ca.SX, W) -> ca.SX:
    """Jrᵀ diag(W) Jr."""
    return ca.mtimes(Jr.T, ca.mtimes(ca.diag(W), Jr))


def _adjoint(ocp: OCP, Z: list, s: SimpleNamespace, c_eff: ca.SX, states: StateBounds) -> tuple[ca.SX, ca.SX]:
    """(∇_u ℓ_k + (∂h/∂u)ᵀ λ_{k+1} per column, Λ): costates (17c) by the exact discrete adjoint of h.

    The state bounds' terms at z_k (k = 1 … N) add their gradients to λ_k: the adjoint of Φ with them in ℓ_k, E.
    """
    N, nx = ocp.N, ocp.nx
    st = _stage(ocp)
    dH = ca.gradient(st.H, ca.vertcat(st.z, st.u))  # one reverse sweep gives H_z and H_u
    stage = ca.Function("H_grad", [st.z, st.u, st.lam, st.p, st.w, *st.W], [dH[:nx], dH[nx:]], {"cse": True})
    terminal = ca.Function("E_grad", [st.z, st.p, st.w], [ca.gradient(st.E, st.z)], {"cse": True})
    terms = state_terms(states)

    def bounded(k: int, lam: ca.SX) -> ca.SX:
        return lam if terms[k] is None else lam + terms[k](Z[k], s.gamma, s.relax, s.mu[:, k - 1], s.rho_x)[1]

    lams = [None] * (N + 1)
    lams[N] = bounded(N, terminal(Z[N], s.P[:, N], c_eff))
    Hu = [None] * N
    for k in reversed(range(N)):
        gz, gu = stage(Z[k], s.U[:, k], lams[k + 1], s.P[:, k], c_eff, *[ob.stage_weight[k] for ob in ocp.objectives])
        lams[k] = gz if k == 0 else bounded(k, gz)
        Hu[k] = gu  # the barrier part −γ ∇(b1 + b2) is added by the caller
    return ca.horzcat(*Hu), ca.horzcat(*lams)


def _blocks(ocp: OCP, n_rhs: int) -> tuple[list, list, list, list]:
    """(inputs, blocks, steps, shifted) of the MX functions of Φ's Hessian by stages.

    inputs: Z, U, Λ, P, c_eff, the barrier's curvature Γ (nu × N), the state bounds' curvature C_z (nx × N+1, on
    H_zz,k's and E_zz's diagonals: solvers.pmp.states), right-hand sides R (nu × n_rhs·N);
    blocks: H_zz, H_zu, H_uu + Γ_k, A, B per stage side by side, E_zz (solvers.pmp.riccati.StageBlocks);
    steps: the Riccati steps D = −(∇²Φ + E)⁻¹ R with their pivot ratio, exact and Gauss-Newton;
    shifted: the same of the exact Hessian with the Marquardt shift (solvers.pmp.riccati.SHIFT).
    One stage function of the Hamiltonian's second derivatives (and the Gauss-Newton ones) and the
    dynamics Jacobians, mapped over the N stages: its code does not grow with N (a loop when compiled).
    """
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    st = _stage(ocp)
    w = ca.vertcat(st.z, st.u)
    Hww = ca.hessian(st.H, w)[0]
    curv, curv_z = ca.SX.sym("curvature", nu), ca.SX.sym("state_curvature", nx)
    Gamma, Gamma_z = ca.diag(curv), ca.diag(curv_z)
    stage = ca.Function("pmp_stage_blocks", [st.z, st.u, st.lam, st.p, st.w, curv, curv_z, *st.W],
                        [Hww[:nx, :nx] + Gamma_z, Hww[:nx, nx:], Hww[nx:, nx:] + Gamma, ca.jacobian(st.h, st.z),
                         ca.jacobian(st.h, st.u), st.G[:nx, :nx] + Gamma_z, st.G[:nx, nx:], st.G[nx:, nx:] + Gamma],
                        {"cse": True})
    terminal = ca.Function("pmp_terminal_block", [st.z, st.p, st.w, curv_z],
                           [ca.hessian(st.E, st.z)[0] + Gamma_z, st.GN + Gamma_z], {"cse": True})
    Z, U, Lam = ca.MX.sym("Z", nx, N + 1), ca.MX.sym("U", nu, N), ca.MX.sym("Lam", nx, N + 1)
    P, c = ca.MX.sym("P", ocp.np_stage, N + 1), ca.MX.sym("c", len(ocp.objectives))
    C, Cz, R = ca.MX.sym("curvature", nu, N), ca.MX.sym("state_curvature", nx, N + 1), ca.MX.sym("R", nu, n_rhs * N)
    W = [ca.DM(ob.stage_weight.T) for ob in ocp.objectives]  # (nr, N): stage k in column k
    Hzz, Hzu, Huu, A, B, Gzz, Gzu, Guu = stage.map(N)(Z[:, :N], U, Lam[:, 1:], P[:, :N], c, C, Cz[:, :N], *W)
    Ezz, GN = terminal(Z[:, N], P[:, N], c, Cz[:, N])
    exact = riccati_solve(Hzz, Hzu, Huu, A, B, Ezz, R, N, n_rhs)
    gauss_newton = riccati_solve(Gzz, Gzu, Guu, A, B, GN, R, N, n_rhs)
    shifted = riccati_solve(Hzz, Hzu, Huu, A, B, Ezz, R, N, n_rhs, SHIFT)
    return [Z, U, Lam, P, c, C, Cz, R], [Hzz, Hzu, Huu, A, B, Ezz], [*exact, *gauss_newton], list(shifted)


def _rollout(ocp: OCP) -> tuple[list, list]:
    """(inputs x̂, Ū, Z̄, k̃, K, α, L, H; output U(α)): the inputs u_k = ū_k + α k̃_k + K_k (z_k − z̄_k) along h from
    x̂, each kept in [l_k, h_k] (columns of L, H; ±∞: unchanged).

    One stage folded over the N stages (mapaccum), K_k in columns k·nx … (k+1)·nx − 1 of K (nu × nx·N).
    """
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    z, ub, zb, kt, K, a = (ca.SX.sym("z", nx), ca.SX.sym("u", nu), ca.SX.sym("zb", nx), ca.SX.sym("k", nu),
                           ca.SX.sym("K", nu, nx), ca.SX.sym("alpha"))
    lo, hi = ca.SX.sym("lo", nu), ca.SX.sym("hi", nu)
    u = ca.fmin(ca.fmax(ub + a * kt + ca.mtimes(K, z - zb), lo), hi)
    stage = ca.Function("pmp_rollout_stage", [z, ub, zb, kt, K, a, lo, hi], [ocp.dynamics(z, u), u])
    x0, U, Zb, Kt = ca.MX.sym("x0", nx), ca.MX.sym("U", nu, N), ca.MX.sym("Z", nx, N + 1), ca.MX.sym("k", nu, N)
    Ks, alpha, Lo, Hi = ca.MX.sym("K", nu, nx * N), ca.MX.sym("alpha"), ca.MX.sym("lo", nu, N), ca.MX.sym("hi", nu, N)
    _, Ua = stage.mapaccum("pmp_rollout_fold", N)(x0, U, Zb[:, :N], Kt, Ks, alpha, Lo, Hi)
    return [x0, U, Zb, Kt, Ks, alpha, Lo, Hi], [Ua]


class Functions(InputBounds):
    """The compiled sweeps of one OCP: H_ω(U), Φ(U), states, costates, the stage blocks of Φ's Hessian."""

    def __init__(self, ocp: OCP, bounded: tuple[int, ...], jit: bool = False) -> None:
        super().__init__(ocp.lbu, ocp.ubu)
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        self.bounded = bounded
        self.states = StateBounds(ocp)
        s = _symbols(ocp, len(bounded))
        Z, J, c_eff, Phi = _forward(ocp, bounded, self, s)
        F_model, Lam = _adjoint(ocp, Z, s, c_eff, self.states)
        U, Zm = s.U, ca.horzcat(*Z)
        F = F_model - s.gamma * ca.horzcat(*[ca.gradient(_barrier(U[:, k], self.lbu, self.ubu), U[:, k])
                                             for k in range(N)])
        ins = [U, s.x0, s.P, s.c, s.gamma, s.delta, s.nu, s.rho, s.mu, s.rho_x, s.relax]
        self._residual = Compiled("pmp_residual", ins, [F, Phi, Zm, Lam, J])
        self._gradient = Compiled("pmp_gradient", ins, [ca.gradient(ca.dot(s.c, J), U)])
        self._objectives = Compiled("pmp_J", ins, [J])
        if bounded:  # the gradients of the bounded objectives: the AL's rank-one Hessian terms
            self._bounded_gradients = Compiled("pmp_bounded_gradients", ins,
                                               [ca.jacobian(J[list(bounded)], ca.vec(U))])
        # The state equalities (the terminal set): their Jacobian G_x = ∂g/∂U, whose columns H⁻¹G_xᵀ are the
        # Riccati's further right-hand sides (the multiplier step of kkt_step). Rows in the order of
        # self.equality_index, (stage k − 1, component j) pairs of states.eq.
        self.equality_index = np.nonzero(self.states.eq)
        n_eq = len(self.equality_index[0])
        if n_eq:
            g = ca.vertcat(*[Z[r + 1][j] for r, j in zip(*self.equality_index)])
            self._equality_jacobian = Compiled("pmp_equality_jacobian", ins, [ca.jacobian(g, ca.vec(U))])
        ins_b, blocks, steps, shifted = _blocks(ocp, 1 + len(bounded) + n_eq)
        self._blocks = Compiled("pmp_blocks", ins_b[:7], blocks)
        self._steps = Compiled("pmp_riccati", ins_b, steps, jit=jit)
        # The shifted step not beside state equalities: there it failed more closed-loop steps (paper-lo-terminal,
        # 100 steps: pmp-cgmres 15 against 8, pmp-newton 4 as before in 2539 iterations against 2496). Compiled on
        # first use: most OCPs' Hessians are never indefinite (C/GMRES calls Newton on its first step only).
        self._shifted_expressions = None if n_eq else (ins_b, shifted, jit)
        self._shifted: Compiled | None = None
        self._rollout = Compiled("pmp_rollout", *_rollout(ocp), jit=jit)
        self._unclipped = (np.full((nu, N), -np.inf), np.full((nu, N), np.inf))
        self._dense = None  # the dense Jacobian of H_ω, built on first use (newton)
        self._sizes = (N, nx, nu)

    # numeric wrappers, U as (nu, N)
    def residual(self, U: np.ndarray, th: Theta, gamma: float) -> tuple:
        """(H_ω, Φ, Z, Λ, J) at U."""
        F, Phi, Z, Lam, J = self._residual(U, *th.args(gamma))
        return F, float(Phi[0, 0]), Z, Lam, J

    def merit(self, U: np.ndarray, th: Theta, gamma: float) -> tuple:
        """residual(U), or Φ = NaN (and nothing else) where U, or its rollout, is not strictly inside the bounds.

        The states are a nonlinear function of U: no fraction-to-boundary rule keeps them inside, so the
        line search backtracks from a trial whose rollout leaves the interior (unless the barrier is relaxed).
        """
        if not self.strictly_inside(U):
            return None, float("nan"), None, None, None
        out = self.residual(U, th, gamma)
        if th.relax == 0 and not self.states.inside(out[2]):
            return None, float("nan"), None, None, None
        return out

    def inside(self, U: np.ndarray, Z: np.ndarray) -> bool:
        """U strictly inside the input bounds and its rollout Z strictly inside the (unshifted) state bounds."""
        return self.strictly_inside(U) and self.states.inside(Z)

    def state_curvature(self, th: Theta, Z: np.ndarray, gamma: float) -> np.ndarray:
        """(nx, N+1): the state bounds' terms' curvature on H_zz,k's (E_zz's) diagonal (solvers.pmp.states)."""
        return self.states.curvature(Z, gamma, th.relax, th.rho_x)

    def blocks(self, U: np.ndarray, th: Theta, Z: np.ndarray, Lam: np.ndarray, J: np.ndarray,
               gamma: float = 0.0) -> StageBlocks:
        """The stage blocks of Φ's Hessian less the input barrier's curvature, at U with its Z, Λ and J.

        The Hamiltonian is weighted by the AL's effective weights c_j + max(0, ν_j + ρ(J_j − δ_j)); the
        state bounds' curvature at barrier weight ``gamma`` is on H_zz's and E_zz's diagonals.
        """
        N, nx, nu = self._sizes
        Hzz, Hzu, Huu, A, B, Ezz = self._blocks(Z, U, Lam, th.P, self._effective(th, J)[0], np.zeros((nu, N)),
                                                self.state_curvature(th, Z, gamma))

        def split(M: np.ndarray, cols: int) -> np.ndarray:  # (rows, cols·N) side by side -> (N, rows, cols)
            return np.ascontiguousarray(M.reshape(M.shape[0], N, cols).transpose(1, 0, 2))

        return StageBlocks(split(Hzz, nx), split(Hzu, nu), split(Huu, nu), split(A, nx), split(B, nu), Ezz)

    def newton_step(self, U: np.ndarray, th: Theta, gamma: float, F: np.ndarray, Z: np.ndarray, Lam: np.ndarray,
                    J: np.ndarray) -> tuple[np.ndarray, bool, tuple]:
        """(d (nu, N), exact Hessian used, feedback for ``trial``): kkt_step less its multiplier step."""
        return self.kkt_step(U, th, gamma, F, Z, Lam, J)[:3]

    def kkt_active(self, th: Theta) -> bool:
        """Whether the Newton step is the KKT step in (U, μ): state equalities, theta.kkt, the state barrier exact.

        Beside objective bounds too (LO stage 2, whose active bounds are further rows of the KKT system): with μ
        fixed per inner solve there, paper-lo-terminal's stage 2 failed on 42 of 100 steps (ν ~ 1e6 … 1e7 on
        J1 ≤ J1* + ε, ε ~ 1e-5, the terminal multipliers as large, ρ_x grown to 1e14). Not while the state
        barrier is relaxed: the equalities met exactly kept the relaxed problem's solution outside the bounds
        (authors-lo-section5's cold start: ṡ = −0.25 … −0.09 at δ = 1e-2 … 1e-4, μ growing to 1e4); the AL
        alone (μ fixed in the solve) lets the iterates inside first.
        """
        return self.states.equalities and th.kkt and th.relax == 0

    def kkt_step(self, U: np.ndarray, th: Theta, gamma: float, F: np.ndarray, Z: np.ndarray, Lam: np.ndarray,
                 J: np.ndarray) -> tuple[np.ndarray, bool, tuple, tuple | None]:
        """(d (nu, N), exact Hessian used (False for the shifted and the Gauss-Newton step alike), feedback for
        ``trial``, multiplier step): the Riccati Newton step (solvers.pmp.riccati).

        The exact step where the Hessian's pivots are positive definite (to rounding), else that of the
        shifted exact Hessian where it is (not beside state equalities), else the Gauss-Newton step.
        The augmented Lagrangian's rank-m term ρ Σ_j ∇J_j ∇J_jᵀ (active bounds j: it
        couples all stages) by Sherman-Morrison-Woodbury on the same factorisation H: with y = −H⁻¹H_ω and
        the columns of Y = H⁻¹Gᵀ, G the rows ∇J_jᵀ, d = y − Y (I/ρ + G Y)⁻¹ G y.

        Active objective bounds (ν_j + ρ(J_j − δ_j) > 0) beside state equalities are held as equalities J_j = δ_j in
        the same KKT system (rows G, columns (H + ρGᵀG)⁻¹Gᵀ by the same SMW), their multiplier step Δν returned with
        Δμ; a bound whose multiplier ν_j + Δν_j + ρ(J_j − δ_j) the step makes negative is left to its AL term alone.

        State equalities g = z − z̄ (the terminal set): the step of the KKT system of min Φ s.t. g = 0 in
        (U, μ), [H G_xᵀ; G_x 0] (d, Δμ) = −(H_ω, g), H the Hessian of Φ with the AL term (ρ_x G_xᵀG_x in it)
        and G_x = ∂g/∂U: with X = H⁻¹G_xᵀ (further right-hand sides of the same recursion, SMW-corrected
        as y), Δμ = (G_x X)⁻¹ (g + G_x y) and d = y − X Δμ, the Newton step of Φ at the multipliers μ + Δμ
        whose linearised rollout meets g + G_x d = 0. The multiplier step is returned as (Δμ (nx, N),
        ΔH_ω = G_xᵀΔμ + GᵀΔν (nu, N), ΔΦ = Δμᵀg + Δνᵀ(J − δ), Δν (n_bounded)) for the caller to apply
        (theta.mu += Δμ, theta.nu += Δν); None without equalities.
        """
        N, nx, nu = self._sizes
        c_eff, active = self._effective(th, J)
        n_b = len(self.bounded)
        rows, cols = self.equality_index
        m = 1 + n_b + len(rows)
        n_eq = len(rows) if self.kkt_active(th) else 0
        R = np.zeros((nu, N, m))
        R[:, :, 0] = F
        G = self._active_gradients(U, th, J)
        if G is not None:
            R[:, :, 1:1 + n_b][:, :, active] = G.reshape(-1, N, nu).transpose(2, 1, 0)
        if n_eq:
            Gx = self._equality_jacobian(U, *th.args(0.0))[0]
            R[:, :, 1 + n_b:] = Gx.reshape(n_eq, N, nu).transpose(2, 1, 0)
            # The Hessian of the Lagrangian at the multipliers μ (its costates with μ on the equalities, not the
            # AL's μ + ρ_x g: with ρ_x = 1e6, g = 1e-4 shifts them by 1e2), plus the penalty's ρ_x G_xᵀG_x.
            Lam = self._residual(U, *th.args(gamma)[:8], 0.0, th.relax)[3]
        args = (Z, U, Lam, th.P, c_eff, self.barrier_derivatives(U, gamma)[1], self.state_curvature(th, Z, gamma),
                R.reshape(nu, N * m))
        out = self._steps.flat(*args)
        exact = bool(out[1][0] > -PIVOT_FLOOR)
        D, _, K, DZ = out[:4] if exact else out[4:]
        if not exact and self._shifted_expressions is not None:
            if self._shifted is None:
                ins_b, shifted, jit = self._shifted_expressions
                self._shifted = Compiled("pmp_riccati_shifted", ins_b, shifted, jit=jit)
            shifted = self._shifted.flat(*args)
            if shifted[1][0] > -PIVOT_FLOOR:
                D, _, K, DZ = shifted
        D = D.reshape(N, m, nu).transpose(2, 0, 1)  # column-major (nu, N·m) -> (nu, N, m)
        DZ = DZ.reshape(N, m, nx).transpose(2, 0, 1)  # δz_{k+1} per right-hand side
        d, dz = D[:, :, 0].copy(), DZ[:, :, 0].copy()
        K = K.reshape(N, nx, nu).transpose(0, 2, 1).copy()  # K_k (N, nu, nx)
        if n_eq:  # X = H⁻¹G_xᵀ and its states' response, in vec U (nu·N, n_eq) and (nx·N, n_eq)
            X = -D[:, :, 1 + n_b:].reshape(nu * N, n_eq, order="F")
            XZ = -DZ[:, :, 1 + n_b:].reshape(nx * N, n_eq, order="F")
        if G is not None:
            y = d.ravel(order="F")
            Y = -D[:, :, 1:1 + n_b][:, :, active].reshape(nu * N, -1, order="F")
            YZ = -DZ[:, :, 1:1 + n_b][:, :, active]
            S = np.eye(len(G)) / th.rho + G @ Y
            coef = np.linalg.solve(S, G @ y)
            d = (y - Y @ coef).reshape(d.shape, order="F")
            dz = dz - YZ @ coef
            if n_eq:  # the columns (H + ρ GᵀG)⁻¹ [G_xᵀ, Gᵀ] of the equalities and the active objective bounds
                YZ = YZ.reshape(nx * N, -1, order="F")
                coef_x = np.linalg.solve(S, G @ np.hstack([X, Y]))
                X = np.hstack([X, Y]) - Y @ coef_x
                XZ = np.hstack([XZ, YZ]) - YZ @ coef_x
        step_mu = None
        if n_eq:
            g = self.states.residual(Z)[rows, cols]
            A, c = Gx, g
            if G is not None:  # the active objective bounds J_j = δ_j as further rows of the KKT system
                A = np.vstack([Gx, G])
                c = np.concatenate([g, (np.ravel(J)[list(self.bounded)] - th.delta)[active]])
            dlam = self._multiplier_step(A, X, c, d.ravel(order="F"))
            dnu = np.zeros(n_b)
            if G is not None:
                dnu[active] = dlam[n_eq:]
                if np.any(active & (th.nu + dnu + th.rho * (np.ravel(J)[list(self.bounded)] - th.delta) < 0)):
                    # A bound whose multiplier the step makes negative: not held as an equality (the AL term alone)
                    A, c, X, XZ, dnu = Gx, g, X[:, :n_eq], XZ[:, :n_eq], np.zeros(n_b)
                    dlam = self._multiplier_step(A, X, c, d.ravel(order="F"))
            y = d.ravel(order="F")
            d = (y - X @ dlam).reshape(d.shape, order="F")
            dz = dz - (XZ @ dlam).reshape(dz.shape, order="F")
            Dmu = np.zeros((nx, N))
            Dmu[cols, rows] = dlam[:n_eq]
            step_mu = (Dmu, (A.T @ dlam).reshape(F.shape, order="F"), float(dlam @ c), dnu)
        # the state response δz_k of the linearised dynamics to d, δz_0 = 0
        dz = np.concatenate([np.zeros((nx, 1)), dz[:, :-1]], axis=1)
        return d, exact, (K, d - np.einsum("kij,jk->ik", K, dz), Z), step_mu

    @staticmethod
    def _multiplier_step(A: np.ndarray, X: np.ndarray, c: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Δλ = (A X)⁻¹ (c + A y): the multipliers' step of the KKT system (least squares where A X is singular)."""
        try:
            return np.linalg.solve(A @ X, c + A @ y)
        except np.linalg.LinAlgError:  # dependent rows (A rank deficient): the least-squares step
            return np.linalg.lstsq(A @ X, c + A @ y, rcond=None)[0]

    def trial(self, U: np.ndarray, th: Theta, feedback: tuple, alpha: float,
              box: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """U(α) = (ū_k + α k̃_k + K_k (z_k(α) − z̄_k))_k along h from x̂, ``feedback`` = (K, k̃, Z̄) of newton_step.

        k̃_k = d_k − K_k δz_k with δz the linearised states' response to d: the curve leaves U along d,
        U(α) = U + α d + O(α²), and K_k feeds the nonlinear states' deviation back (solvers.pmp.newton).
        ``box``: each input kept in it (projection_box(U): within the fraction-to-boundary rule's share of its gaps,
        the projected search path of solvers.pmp.newton._backtrack, strictly inside the bounds for every α).
        """
        K, kt, Z = feedback
        low, high = self._unclipped if box is None else box
        return self._rollout(th.x0, U, Z, kt, K.transpose(1, 0, 2).reshape(K.shape[1], -1), alpha, low, high)[0]

    def model_curvature(self, U: np.ndarray, th: Theta, gamma: float) -> np.ndarray:
        """diag ∇²Φ less the input barrier's curvature, (nu, N): the model part of the Jacobian's diagonal."""
        _, _, Z, Lam, J = self.residual(U, th, gamma)
        D = hessian_diagonal(self.blocks(U, th, Z, Lam, J, gamma))
        G = self._active_gradients(U, th, J)
        if G is not None:
            D = D + th.rho * np.sum(G**2, axis=0).reshape(D.shape, order="F")
        return D

    def newton(self, U: np.ndarray, th: Theta, gamma: float) -> tuple:
        """(H_ω, its dense Jacobian ∇²Φ by AD, Φ): an independent check of the structured step; unused by the solve.

        Built on first use: its AD costs ~N³ (seconds at N = 40).
        """
        if self._dense is None:
            f = self._residual.function
            ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
            F, Phi = f.call(ins)[:2]
            # (Eliminating common subexpressions of the dense Jacobian costs more to build than it saves.)
            self._dense = Compiled("pmp_newton", ins, [F, ca.jacobian(ca.vec(F), ca.vec(ins[0])), Phi], cse=False)
        F, Jac, Phi = self._dense(U, *th.args(gamma))
        return F, Jac, float(Phi[0, 0])

    def _effective(self, th: Theta, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(c_eff, active): the AL's weights c_j + max(0, ν_j + ρ(J_j − δ_j)) and which bounds' terms are active."""
        c = np.array(th.c, float)
        m = th.nu + th.rho * (np.ravel(J)[list(self.bounded)] - th.delta)
        c[list(self.bounded)] += np.maximum(0.0, m)
        return c, m > 0

    def _active_gradients(self, U: np.ndarray, th: Theta, J: np.ndarray) -> np.ndarray | None:
        """∇J_j in vec U (rows) of the bounded objectives whose AL term is active, or None."""
        if not self.bounded:
            return None
        active = self._effective(th, J)[1]
        if not np.any(active):
            return None
        return self._bounded_gradients(U, *th.args(0.0))[0][active]

    def gradient(self, U: np.ndarray, th: Theta) -> np.ndarray:
        return self._gradient(U, *th.args(0.0))[0]

    def objectives(self, U: np.ndarray, th: Theta) -> np.ndarray:
        return self._objectives(U, *th.args(0.0))[0].ravel()

