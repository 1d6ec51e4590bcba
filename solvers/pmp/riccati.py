"""The single-shooting Newton step of the PMP backends in O(N): a Riccati recursion over the stages.

At inputs U with the forward-simulated states z_k (17a), (17d) and the exact discrete
costates λ_k (17c), the Hessian of Φ(U) is the reduced Hessian of the multiple-shooting
quadratic model

    min  Σ_k ½ [dz_k; du_k]ᵀ [H_zz,k  H_zu,k; H_uz,k  H_uu,k + Γ_k] [dz_k; du_k] + r_kᵀ du_k + ½ dz_Nᵀ E_zz dz_N
    s.t. dz_0 = 0,  dz_{k+1} = A_k dz_k + B_k du_k,

H the Hamiltonian of (17) without the barrier (its second derivatives in (z_k, u_k) at λ_{k+1}),
A_k = ∂h/∂z, B_k = ∂h/∂u, Γ_k = γ diag(1/(u − lb)² + 1/(ub − u)²) the barrier's curvature,
E_zz the terminal cost's Hessian, r_k = H_ω,k (17e). Eliminating du_k backwards gives
the cost-to-go dz_kᵀ P_k dz_k / 2 + p_kᵀ dz_k:

    Q_uu = H_uu,k + Γ_k + B_kᵀ P_{k+1} B_k,   Q_uz = H_uz,k + B_kᵀ P_{k+1} A_k,
    K_k = −Q_uu⁻¹ Q_uz,   P_k = H_zz,k + A_kᵀ P_{k+1} A_k + Q_uzᵀ K_k,   P_N = E_zz,
    k_k = −Q_uu⁻¹ (r_k + B_kᵀ p_{k+1}),   p_k = A_kᵀ p_{k+1} + Q_uzᵀ k_k,   p_N = 0,

then du_k = K_k dz_k + k_k forwards from dz_0 = 0: the Newton step (∇²Φ) d = −H_ω, for
several right-hand sides at once (the augmented Lagrangian's, solvers.pmp.functions).

The Q_uu are the pivots of a block factorisation of ∇²Φ, so ∇²Φ is positive definite iff
all are; their Cholesky factors' pivots s_j report it (``ratio`` = min_j s_j / Q_uu,jj over
the stages, > 0 iff positive definite). The modification where it is not:

* A Marquardt shift: the exact recursion on ∇²Φ + SHIFT·diag|diag ∇²Φ| (Q_uu,k + SHIFT·|diag(H_uu,k
  + B_kᵀ G_{k+1} B_k)|, G as in hessian_diagonal, carried along the same backward sweep), a
  modification relative to each input's own curvature, which spans 1e-3 … 1e9 (forces at the
  horizon's end, the path input at its start). Where it too is indefinite:
* the same recursion on the Gauss-Newton model (2 Σ_i c_i ∂r_iᵀ diag(W_i) ∂r_i in place of
  the Hamiltonian's second derivatives: positive semidefinite, and with the barrier's Γ_k
  positive definite), whose step is a descent direction of Φ. Functions.kkt_step takes the exact
  step where its ratio > −PIVOT_FLOOR, else the shifted one where its ratio is (not beside state
  equalities, where there is no shifted step), else the Gauss-Newton one.
* Every Cholesky pivot is floored, s_j ← max(s_j, PIVOT_FLOOR·|Q_uu,jj|): the exact
  factorisation of Q_uu + E, E ≥ 0 diagonal (a modified Cholesky factorisation), so the
  Gauss-Newton step stays a descent direction where an input has no barrier (no bound)
  and no curvature, and the exact step where a pivot is positive to rounding only.

The recursions are CasADi functions folded over the stages (``mapaccum``: code of one
stage, a loop when compiled): the exact and Gauss-Newton ones one call per Newton iteration
with the stage blocks, the shifted one a second call where the exact Hessian is indefinite.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

PIVOT_FLOOR = 1e-10
# The Marquardt shift. paper-ws, N = 160: the exact Hessian is indefinite along most of each warm solve
# (at one iterate 72 negative eigenvalues down to −4.9, mostly yaw torque, its largest 6e11), and the
# Gauss-Newton steps shrank |H_ω| only ~13 % per iteration (median 26 per warm step, 1 of 100 at
# max_iter); scaled by diag ∇²Φ its smallest eigenvalue was −3e-7. With 1e-6: median 9, none failed.
# Larger shifts slowed it (30 closed-loop steps: 514 iterations; 1e-5: 670; 1e-4: 1577, 10 steps failed),
# a ladder from 1e-8 up too (911: steps of a barely positive definite matrix).
SHIFT = 1e-6
TINY = 1e-300


@dataclass(frozen=True)
class StageBlocks:
    """The model's second-order data per stage, arrays (N, ·, ·), and the terminal Hessian (nx, nx).

    Huu holds the barrier's curvature on its diagonal where it is asked for.
    """

    Hzz: np.ndarray  # (N, nx, nx): the Hamiltonian's second derivatives
    Hzu: np.ndarray  # (N, nx, nu)
    Huu: np.ndarray  # (N, nu, nu)
    A: np.ndarray  # (N, nx, nx)
    B: np.ndarray  # (N, nx, nu)
    Ezz: np.ndarray  # (nx, nx)


def _cholesky_solve(Q: ca.SX, rhs: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(X, ratio): X = (Q + E)⁻¹ rhs by the pivot-floored Cholesky factor; ratio = min_j s_j / |Q_jj|."""
    n = Q.shape[0]
    L = [[ca.SX(0)] * n for _ in range(n)]
    ratio = ca.SX(np.inf)
    for j in range(n):
        scale = ca.fmax(ca.fabs(Q[j, j]), TINY)
        s = Q[j, j] - sum((L[j][i] ** 2 for i in range(j)), ca.SX(0))
        ratio = ca.fmin(ratio, s / scale)
        L[j][j] = ca.sqrt(ca.fmax(s, PIVOT_FLOOR * scale))
        for i in range(j + 1, n):
            L[i][j] = (Q[i, j] - sum((L[i][m] * L[j][m] for m in range(j)), ca.SX(0))) / L[j][j]
    cols = []
    for c in range(rhs.shape[1]):
        y = [None] * n
        for i in range(n):
            y[i] = (rhs[i, c] - sum((L[i][m] * y[m] for m in range(i)), ca.SX(0))) / L[i][i]
        x = [None] * n
        for i in reversed(range(n)):
            x[i] = (y[i] - sum((L[m][i] * x[m] for m in range(i + 1, n)), ca.SX(0))) / L[i][i]
        cols.append(ca.vertcat(*x))
    return ca.horzcat(*cols), ratio


def _backward_stage(nx: int, nu: int, m: int, shift: float) -> ca.Function:
    """(vec(P, p[, G]), H_zz, H_zu, H_uu, A, B, r) → (the same one stage earlier, K, k, ratio): one Riccati step.

    With ``shift`` > 0, Q_uu gains shift·|diag(H_uu + BᵀGB)|, G_k = H_zz + AᵀG_{k+1}A carried after P and p.
    """
    Pp = ca.SX.sym("Pp", nx * nx * (2 if shift else 1) + nx * m)
    Hzz, Hzu, Huu = ca.SX.sym("Hzz", nx, nx), ca.SX.sym("Hzu", nx, nu), ca.SX.sym("Huu", nu, nu)
    A, B, r = ca.SX.sym("A", nx, nx), ca.SX.sym("B", nx, nu), ca.SX.sym("r", nu, m)
    P = ca.reshape(Pp[:nx * nx], nx, nx)
    p = ca.reshape(Pp[nx * nx:nx * nx + nx * m], nx, m)
    BP = ca.mtimes(B.T, P)
    Q = Huu + ca.mtimes(BP, B)
    Q = 0.5 * (Q + Q.T)
    carried = []
    if shift:
        G = ca.reshape(Pp[nx * nx + nx * m:], nx, nx)
        Q += shift * ca.diag(ca.fabs(ca.diag(Huu + ca.mtimes(B.T, ca.mtimes(G, B)))))
        carried = [ca.vec(Hzz + ca.mtimes(A.T, ca.mtimes(G, A)))]
    Quz = Hzu.T + ca.mtimes(BP, A)
    X, ratio = _cholesky_solve(Q, ca.horzcat(Quz, r + ca.mtimes(B.T, p)))
    K, kff = -X[:, :nx], -X[:, nx:]
    P_new = Hzz + ca.mtimes(A.T, ca.mtimes(P, A)) + ca.mtimes(Quz.T, K)
    P_new = 0.5 * (P_new + P_new.T)
    p_new = ca.mtimes(A.T, p) + ca.mtimes(Quz.T, kff)
    return ca.Function("pmp_riccati_stage", [Pp, Hzz, Hzu, Huu, A, B, r],
                       [ca.vertcat(ca.vec(P_new), ca.vec(p_new), *carried), K, kff, ratio], {"cse": True})


def _forward_stage(nx: int, nu: int, m: int) -> ca.Function:
    """(dz, K, k, A, B) → (dz_{k+1}, du_k): the step rolled forwards."""
    dz = ca.SX.sym("dz", nx * m)
    K, kff = ca.SX.sym("K", nu, nx), ca.SX.sym("k", nu, m)
    A, B = ca.SX.sym("A", nx, nx), ca.SX.sym("B", nx, nu)
    dZ = ca.reshape(dz, nx, m)
    du = ca.mtimes(K, dZ) + kff
    return ca.Function("pmp_riccati_forward", [dz, K, kff, A, B], [ca.vec(ca.mtimes(A, dZ) + ca.mtimes(B, du)), du],
                       {"cse": True})


def riccati_solve(Hzz: ca.MX, Hzu: ca.MX, Huu: ca.MX, A: ca.MX, B: ca.MX, Ezz: ca.MX, R: ca.MX,
                  N: int, m: int, shift: float = 0.0) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
    """(D, ratio, K, DZ): the steps (∇²Φ + E) D = −R, the smallest pivot ratio, the feedback gains and the
    state steps of the rollout, as MX expressions; E includes shift·diag|diag ∇²Φ| with ``shift``.

    The blocks side by side per stage (H_zz: nx × nx·N, …), R (nu × m·N): stage k's m right-hand sides in
    columns k·m … k·m + m − 1, as D.
    """
    nx, nu = A.shape[0], Huu.shape[0]
    back = _backward_stage(nx, nu, m, shift).mapaccum("pmp_riccati_backward", N)
    forward = _forward_stage(nx, nu, m).mapaccum("pmp_riccati_rollout", N)

    def reverse(M: ca.MX, width: int) -> ca.MX:  # stage blocks in the order N−1 … 0 (one indexing node)
        return M[:, list(np.arange(N * width).reshape(N, width)[::-1].ravel())]

    start = ca.vertcat(ca.vec(Ezz), ca.DM.zeros(nx * m), *([ca.vec(Ezz)] if shift else []))
    _, K, kff, ratio = back(start, reverse(Hzz, nx), reverse(Hzu, nu), reverse(Huu, nu), reverse(A, nx),
                            reverse(B, nu), reverse(R, m))
    K = reverse(K, nx)
    DZ, D = forward(ca.DM.zeros(nx * m), K, reverse(kff, m), A, B)
    return D, ca.mmin(ratio), K, DZ


def hessian_diagonal(blocks: StageBlocks) -> np.ndarray:
    """diag ∇²Φ per input, (nu, N): diag(H_uu,k + B_kᵀ G_{k+1} B_k), G_k = H_zz,k + A_kᵀ G_{k+1} A_k, G_N = E_zz."""
    N, nu = blocks.Huu.shape[0], blocks.Huu.shape[1]
    out = np.empty((nu, N))
    G = blocks.Ezz
    for k in reversed(range(N)):
        A, B = blocks.A[k], blocks.B[k]
        out[:, k] = np.diag(blocks.Huu[k]) + np.einsum("ij,ik,kj->j", B, G, B)
        G = blocks.Hzz[k] + A.T @ G @ A
    return out
