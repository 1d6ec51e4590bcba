"""Positive semidefinite Hessian blocks for the QP: which curvature, and how it is made convex.

* The exact Hessian of L = Σ c_i J_i + Σ ν_j (J_j − δ_j) + λᵀ g is made convex without changing
  the QP on its feasible set when the reduced Hessian is positive definite (the Riccati-based,
  sparsity-preserving convexification of riccati_convexify), and with its stage blocks
  mirrored (|eigenvalue|) or clipped where it is not (far from a solution);
* or the Gauss-Newton matrix Σ (c_i + ν_i) 2 J_rᵀ W J_r ("gauss-newton", the RTI default).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.linalg.lapack import dposv as _dposv

from solvers.sqp.model import Evaluation


def curvature_weights(exact: bool, total: np.ndarray, nu: np.ndarray, bounded: tuple,
                      cones: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Weights of the exact (se) and Gauss-Newton (sg) objective curvature in the Hessian blocks, from the
    objectives' weights in the Lagrangian, c + Σ ν_j e_j (kkt.multiplier_weights)."""
    if exact:
        return total, np.zeros_like(total)
    sg = total.copy()
    for j, v in zip(bounded, nu):
        if j in cones:
            sg[j] -= v  # the cone carries ν · 2 J_rᵀ W J_r itself
    return np.zeros_like(total), sg


def convexify_blocks(H: np.ndarray, how: str, floor: float) -> np.ndarray:
    """Symmetric blocks with their eigenvalues mirrored (|λ|) or clipped, and floored at ``floor``."""
    w, V = np.linalg.eigh(H)
    w = np.maximum(np.abs(w) if how == "mirror" else w, floor)
    return (V * w[..., None, :]) @ np.swapaxes(V, -1, -2)


def riccati_convexify(H: np.ndarray, HN: np.ndarray, A: np.ndarray, B: np.ndarray, b: np.ndarray,
                      floor: float, project: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Stage blocks made positive definite without changing the QP on its feasible set.

    The sparsity-preserving convexification of Verschueren et al. (2017): with e_{k+1} =
    C_k v_k + b_{k+1} (C_k = [A_k B_k], v_k = (d_z,k, d_u,k)), the term ½ eᵀ P_{k+1} e moves from
    block k+1 to block k as ½ v_kᵀ C_kᵀ P C_k v_k + (C_kᵀ P b_{k+1})ᵀ v_k, which leaves the objective
    unchanged wherever the dynamics rows hold (z_0 is fixed by its own row). P_k is the
    Riccati cost-to-go, so the blocks are M_k − diag(P_k, 0) with M_k = H_k + C_kᵀ P_{k+1} C_k (Schur
    complement ``floor``·I), positive definite exactly when every M_uu,k is, i.e. when the
    condensed (reduced) Hessian is: the exact Hessian is kept wherever the QP is convex on its
    feasible set. The equality multipliers of the modified QP exceed the unmodified one's by P_k d_z,k.
    Returns (H̃, H̃_N, Δq, P (N+1, nx, nx)), or None where some M_uu,k is not positive definite.

    ``project`` ("mirror" or "clip"): where M_uu,k is not positive definite, its eigenvalues are
    mirrored (|λ|) or clipped, floored at ``floor``, and the recursion goes on (Verschueren et al.'s
    projection): the QP is then the original one with H_uu,k + Δ_k, Δ_k ⪰ 0 at those stages only,
    the exact Hessian everywhere else (never None).
    """
    N, nx = A.shape[0], A.shape[1]
    eye = floor * np.eye(nx)
    C = np.concatenate([A, B], axis=2)
    Ht = H.copy()
    Ps = np.empty((N + 1, nx, nx))
    PCs = np.empty_like(C)
    Ps[N] = HN - eye
    for k in range(N - 1, -1, -1):
        PC = PCs[k] = Ps[k + 1] @ C[k]
        M = Ht[k]
        M += C[k].T @ PC
        Muz = M[nx:, :nx]
        chol, K, info = _dposv(M[nx:, nx:], Muz, lower=1)
        if info != 0 or np.min(np.diagonal(chol)) ** 2 < floor:
            if project is None:
                return None
            w, V = np.linalg.eigh(M[nx:, nx:])
            # Floored relative to the largest too, so that K stays computable (eigenvalues 1e10 beside 1e-8).
            w = np.maximum(np.abs(w) if project == "mirror" else w, max(floor, 1e-12 * float(np.max(np.abs(w)))))
            M[nx:, nx:] = (V * w) @ V.T
            K = V @ ((V.T @ Muz) / w[:, None])
        P = M[:nx, :nx] - Muz.T @ K - eye
        P = Ps[k] = 0.5 * (P + P.T)  # rounding would make the recursion drift from symmetry
        M[:nx, :nx] -= P
        M[:nx, nx:] = Muz.T
    dq = np.einsum("kij,ki->kj", PCs, b[1:])
    return Ht, eye.copy(), dq.ravel(), Ps


# IPOPT's inertia correction: the shifts δ (relative to the largest diagonal entry of H) tried in turn on
# H + δI before the per-stage projection of M_uu,k; the smallest that makes the recursion succeed is kept.
# Larger shifts slow the iteration to a crawl (measured: δ from 1e-4 up, 15 of 51 cold solves pass);
# the projection alone, or block mirroring, end in other local minima more often (41, 38 of 51; 42 here).
# A shift far above the reduced Hessian's small eigenvalues crawls too, where the solution is nearly singular
# (a terminal set beside a flat objective): on authors-lo-section5's stage 1 the reduced Hessian has 0 and
# 4e-5 … 131 beside a largest diagonal entry of 2e5, and δ from 1e-8 (2e-3) cut the KKT residual by 2 % per
# full step, to max_iter. From 1e-12, 100-step closed loops fail 0 of 100 steps on paper-lo-terminal (96 and 94
# before, PIQP and Clarabel) and 1 on authors-lo-section5 (33 and 19); the WS scenarios are unchanged.
SHIFTS = tuple(10.0 ** e for e in range(-12, -4))
PROJECT = True
ACTIVE_RHO = (1.0, 1e3, 1e6)  # curvature on the active bounds, relative to the Hessian's diagonal: tried in turn
# A recursion whose cost-to-go P_k exceeds this many times the Hessian's largest diagonal entry is not used: its
# blocks carry terms of that size which cancel on the feasible set, beyond what double precision resolves. From
# paper-ws's cold start at N = 80, P reached 1.5e22 × the diagonal (the unstable open loop over 80 stages): native
# Clarabel reported NumericalError (and the SQP retried with mirrored blocks), while Clarabel through cvxpy returned
# "optimal", a step of 500 in the ∞-norm, and every step of that closed loop ended at max_iter (25 of 25). Where the
# recursion worked (closed loops of paper-lo at N = 40, authors-lo-section5 and paper-lo-terminal at N = 20, line-lo
# at N = 40, paper-ws's warm steps at N = 80), P stayed within 1.6e10 × the diagonal. Refused, the blocks are mirrored.
RICCATI_LIMIT = 1e13


def active_curvature(H: np.ndarray, HN: np.ndarray, q: np.ndarray, active: np.ndarray, centre: np.ndarray,
                     rho: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """H + ρ Σ_{j active} e_j e_jᵀ and q − ρ c_j e_j: the term ½ ρ (d_j − c_j)² on each active bound d_j = c_j.

    Where the QP keeps those bounds active the term and its gradient vanish at its solution, so the
    solution and every multiplier are the unmodified QP's; it only removes, from the Riccati
    recursion, curvature along directions the active bounds exclude (bang-bang inputs, a terminal
    set), where the full-space reduced Hessian may be indefinite while the problem's second-order
    conditions (on the free directions) hold.
    """
    N, nv = H.shape[0], H.shape[1]
    pen = np.where(active, rho, 0.0)
    H, HN, q = H.copy(), HN.copy(), q - pen * centre
    idx = np.arange(nv)
    H[:, idx, idx] += pen[: N * nv].reshape(N, nv)
    HN[np.diag_indices(HN.shape[0])] += pen[N * nv :]
    return H, HN, q


def exact_qp_hessian(ev: Evaluation, b: np.ndarray, q: np.ndarray, nu: np.ndarray, cones: tuple, how: str,
                     floor: float, mirror: bool = False, active: np.ndarray | None = None,
                     centre: np.ndarray | None = None, riccati: Callable | None = None) -> tuple:
    """Positive semidefinite blocks for the exact Hessian of the Lagrangian (see riccati_convexify).

    With a cone, the cone itself carries ν · 2 J_rᵀ W J_r of the bounded objective: the blocks
    should hold the rest. When that rest is not convex on the feasible set, the blocks keep the
    whole Lagrangian Hessian (the cone's curvature then counts twice: a safe, slower step), and
    when even that is not, the recursion projects M_uu,k where it must (riccati_convexify's
    ``project``); ``mirror`` asks for every block mirrored (or clipped: ``how``) instead, the retry
    of a QP that failed numerically. ``active`` (a mask over d)
    marks the bounds held active at w, d_j = ``centre``_j: they get the curvature of
    active_curvature (ρ = ACTIVE_RHO × the Hessian's largest diagonal entry, the next where the
    recursion still fails), which leaves the QP's solution unchanged while they stay active.
    Returns (H, H_N, q, P or None, modified, ρ_j per entry of d (0 where none)): with the QP's
    solution d, λ_b + ρ_j (d_j − c_j) are the unmodified QP's bound multipliers.
    ``riccati``: riccati_convexify without projection, compiled with the active bounds' curvature
    (solvers/sqp/riccati.py); the NumPy recursion without it.
    """
    N, nv = ev.H.shape[0], ev.H.shape[1]
    recursion = riccati or riccati_convexify
    candidates = [without_cones(ev, nu)] if cones else []
    candidates.append((ev.H, ev.HN))
    rhos = [0.0]
    if active is not None and active.any():
        rhos = [r * ev.hdiag for r in ACTIVE_RHO]  # ev.hdiag = max(1, |diagonal entries of H_k, H_N|)
    centre = np.zeros_like(q) if centre is None else centre
    for i, (H0, HN0) in enumerate([] if mirror else candidates):
        for rho in rhos:
            pen = _penalty(active, rho, q)
            if riccati is not None:  # the active bounds' curvature and the recursion in one compiled call
                out = riccati.convexify(H0, HN0, ev.A, ev.B, b, floor, q, pen, centre)
                if out is not None and _resolved(out[3], ev.hdiag):
                    return (*out, i, pen)
                continue
            H, HN, qa = active_curvature(H0, HN0, q, active, centre, rho) if rho else (H0, HN0, q)
            out = riccati_convexify(H, HN, ev.A, ev.B, b, floor)
            if out is not None and _resolved(out[3], ev.hdiag):
                Ht, HtN, dq, Ps = out
                qt = qa.copy()
                qt[: N * nv] += dq
                return Ht, HtN, qt, Ps, i, pen
    H, HN = candidates[-1]
    qm = q
    if rhos[0]:
        H, HN, qm = active_curvature(H, HN, q, active, centre, rhos[0])
    if not mirror and SHIFTS:
        # Not convex on the feasible set: IPOPT's inertia correction, H + δI with the smallest δ that
        # makes the recursion succeed (δ relative to the largest diagonal entry).
        scale = max(1.0, float(np.max(np.abs(np.diagonal(H, axis1=1, axis2=2)))))
        eye_v, eye_x = np.eye(nv), np.eye(HN.shape[0])
        for shift in SHIFTS:
            out = recursion(H + shift * scale * eye_v, HN + shift * scale * eye_x, ev.A, ev.B, b, floor)
            if out is not None and _resolved(out[3], ev.hdiag):
                Ht, HtN, dq, Ps = out
                qt = qm.copy()
                qt[: N * nv] += dq
                return Ht, HtN, qt, Ps, len(candidates), _penalty(active, rhos[0], q)
    if not mirror and PROJECT:
        # Not convex on the feasible set: the Riccati recursion with M_uu,k projected where it must be
        # (the exact Hessian elsewhere), rather than every block mirrored.
        Ht, HtN, dq, Ps = riccati_convexify(H, HN, ev.A, ev.B, b, floor, how)
        if _resolved(Ps, ev.hdiag):
            qt = qm.copy()
            qt[: N * nv] += dq
            return Ht, HtN, qt, Ps, len(candidates), _penalty(active, rhos[0], q)
    return (convexify_blocks(H, how, floor), convexify_blocks(HN, how, floor), qm, None, len(candidates),
            _penalty(active, rhos[0], q))


def without_cones(ev: Evaluation, nu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H_k, H_N) less ν_j · 2 J_rᵀ W J_r of each cone-bounded objective: the curvature the cones do not carry."""
    gn = sum(2.0 * v * np.einsum("kri,krj->kij", Jw, Jw) for v, Jw in zip(nu, ev.cone_J))
    gnN = sum(2.0 * v * JN.T @ JN for v, JN in zip(nu, ev.cone_JN))
    return ev.H - gn, ev.HN - gnN


def _resolved(Ps: np.ndarray, hdiag: float) -> bool:
    """Whether the recursion's P_k stay within RICCATI_LIMIT × max(1, |diag H|) (NaN: not)."""
    return bool(abs(Ps).max() <= RICCATI_LIMIT * hdiag)


def _penalty(active: np.ndarray | None, rho: float, q: np.ndarray) -> np.ndarray:
    return np.where(active, rho, 0.0) if rho and active is not None else np.zeros_like(q)
