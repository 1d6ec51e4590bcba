"""The Riccati recursion of convexify.riccati_convexify as one CasADi function (no Python loop over stages).

One stage function, M_k = H_k + C_kᵀ P_{k+1} C_k, the Cholesky factor of M_uu,k written out entry by
entry (its pivots returned, so that a failed stage is seen from outside: the caller falls back to the
NumPy recursion, which can project M_uu,k), K_k = M_uu,k⁻¹ M_uz,k, P_k = M_zz,k − M_uz,kᵀ K_k − floor·I,
called for k = N−1 … 0. Evaluated through solvers.compiled.Compiled: in CasADi's virtual machine the
stages are inlined; compiled (``jit``) the C code calls the one stage N times (inlined, its compile
time grew with N: 16.5 s at N = 10). Array layouts: see Riccati.__call__.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from solvers.compiled import Compiled, compiled_or_inlined
from solvers.sqp.qp.pattern import structural


def _cholesky_solve(M: ca.SX, R: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(M⁻¹ R, the pivots of M's Cholesky factorisation), M symmetric; a pivot ≤ 0 is floored to stay finite."""
    n, m = M.shape[0], R.shape[1]
    L = [[None] * n for _ in range(n)]
    pivots = []
    for j in range(n):
        p = M[j, j] - sum((L[j][k] ** 2 for k in range(j)), 0)
        pivots.append(p)
        L[j][j] = ca.sqrt(ca.fmax(p, 1e-300))
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), 0)) / L[j][j]
    X = [[None] * m for _ in range(n)]
    for c in range(m):
        y = [None] * n
        for i in range(n):
            y[i] = (R[i, c] - sum((L[i][k] * y[k] for k in range(i)), 0)) / L[i][i]
        for i in range(n - 1, -1, -1):
            X[i][c] = (y[i] - sum((L[k][i] * X[k][c] for k in range(i + 1, n)), 0)) / L[i][i]
    return ca.vertcat(*[ca.horzcat(*row) for row in X]), ca.vertcat(*pivots)


@lru_cache(maxsize=None)
def _stage(nx: int, nu: int, a_pattern: tuple[int, ...] | None, b_pattern: tuple[int, ...] | None) -> ca.Function:
    """One step of the recursion: (P_{k+1}, H_k, A_kᵀ, B_kᵀ, b_{k+1}, floor) → (P_k, H̃_kᵀ, Δq_k, pivots).

    A_k and B_k are read on their structural nonzeros only (patterns as QPStructure's; None: dense).
    """
    nv = nx + nu
    P, H = ca.SX.sym("P", nx, nx), ca.SX.sym("H", nv, nv)
    At, Bt, b, floor = ca.SX.sym("At", nx, nx), ca.SX.sym("Bt", nu, nx), ca.SX.sym("b", nx), ca.SX.sym("floor")
    C = ca.horzcat(structural(At.T, a_pattern), structural(Bt.T, b_pattern))
    PC = ca.mtimes(P, C)
    M = H + ca.mtimes(C.T, PC)
    Muz = M[nx:, :nx]
    K, pivots = _cholesky_solve(M[nx:, nx:], Muz)
    Pk = M[:nx, :nx] - ca.mtimes(Muz.T, K) - floor * ca.SX.eye(nx)
    Pk = 0.5 * (Pk + Pk.T)  # rounding would make the recursion drift from symmetry
    Ht = ca.vertcat(ca.horzcat(M[:nx, :nx] - Pk, Muz.T), ca.horzcat(Muz, M[nx:, nx:])).T
    return ca.Function("riccati_stage", [P, H, At, Bt, b, floor], [Pk, Ht, ca.mtimes(PC.T, b), pivots])


def _recursion(N: int, nx: int, nu: int, jit: bool, a_pattern: tuple[int, ...] | None,
               b_pattern: tuple[int, ...] | None) -> Compiled:
    """The recursion as one function (Riccati.convexify's inputs and outputs); SX with the stages inlined, or with
    ``jit`` MX calling the stage N times."""
    nv = nx + nu
    n = N * nv + nx
    X = ca.MX if jit else ca.SX
    # Inputs laid out so that the C-order ravel of the (N, ·, ·) NumPy arrays is their column-major one:
    # blocks stacked side by side, each transposed.
    H = X.sym("H", nv, nv * N)  # block k: H_kᵀ (= H_k)
    HN = X.sym("HN", nx, nx)
    At = X.sym("At", nx, nx * N)  # block k: A_kᵀ
    Bt = X.sym("Bt", nu, nx * N)  # block k: B_kᵀ
    b = X.sym("b", nx, N + 1)
    floor = X.sym("floor")
    q, pen, centre = X.sym("q", n), X.sym("pen", n), X.sym("centre", n)
    stage = _stage(nx, nu, a_pattern, b_pattern)
    # The active bounds' term ½ ρ_j (d_j − c_j)²: ρ_j on the diagonal, −ρ_j c_j in q.
    P = HN + ca.diag(pen[N * nv :]) - floor * X.eye(nx)
    Ht, Ps, dq, pivots = [None] * N, [None] * (N + 1), [None] * N, [None] * N
    Ps[N] = P
    for k in range(N - 1, -1, -1):  # SX: unrolled at build time; MX: N calls of the stage
        Hk = H[:, k * nv : (k + 1) * nv] + ca.diag(pen[k * nv : (k + 1) * nv])
        P, Ht[k], dq[k], pivots[k] = stage(P, Hk, At[:, k * nx : (k + 1) * nx],
                                          Bt[:, k * nx : (k + 1) * nx], b[:, k + 1], floor)
        Ps[k] = P
    qa = q - pen * centre
    qt = ca.vertcat(qa[: N * nv] + ca.vertcat(*dq), qa[N * nv :])
    return Compiled("sqp_riccati", [H, HN, At, Bt, b, floor, q, pen, centre],
                    [ca.horzcat(*Ht), qt, ca.horzcat(*Ps), ca.vertcat(*pivots)], jit=jit,
                    cse=False)  # CSE of the unrolled graph costs seconds; each stage had its own


class Riccati:
    """riccati_convexify without projection, one compiled call: (H̃, H̃_N, Δq, P) or None where a pivot < floor.

    ``convexify`` adds the active bounds' curvature first (convexify.active_curvature) in the same call.
    """

    def __init__(self, N: int, nx: int, nu: int, jit: bool = False, a_pattern: tuple[int, ...] | None = None,
                 b_pattern: tuple[int, ...] | None = None) -> None:
        nv = nx + nu
        self.N, self.nx, self.nu, self.nv = N, nx, nu, nv
        self._f = compiled_or_inlined(lambda calls: _recursion(N, nx, nu, calls, a_pattern, b_pattern), jit)
        self._zero = np.zeros(N * nv + nx)

    def convexify(self, H: np.ndarray, HN: np.ndarray, A: np.ndarray, B: np.ndarray, b: np.ndarray, floor: float,
                  q: np.ndarray, pen: np.ndarray,
                  centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """(H̃, H̃_N, q̃, P) of the blocks with the curvature ``pen`` on the bounds d_j = ``centre``_j
        (convexify.active_curvature), q̃ = q − pen·centre + Δq; None where a pivot < floor."""
        N, nx, nv = self.N, self.nx, self.nv
        Ht, qt, Ps, pivots = self._f.flat(H.ravel(), HN, A.ravel(), B.ravel(), b.ravel(), floor, q, pen, centre)
        if not np.all(pivots >= floor):  # NaN included
            return None
        return Ht.reshape(N, nv, nv).copy(), floor * np.eye(nx), qt.copy(), Ps.reshape(N + 1, nx, nx).copy()

    def __call__(self, H: np.ndarray, HN: np.ndarray, A: np.ndarray, B: np.ndarray, b: np.ndarray,
                 floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """As riccati_convexify(H, HN, A, B, b, floor): H (N, nv, nv), A (N, nx, nx), B (N, nx, nu), b (N+1, nx)."""
        out = self.convexify(H, HN, A, B, b, floor, self._zero, self._zero, self._zero)
        if out is None:
            return None
        Ht, HtN, qt, Ps = out
        return Ht, HtN, qt[: self.N * self.nv], Ps


@lru_cache(maxsize=8)
def riccati_for(N: int, nx: int, nu: int, jit: bool = False, a_pattern: tuple[int, ...] | None = None,
                b_pattern: tuple[int, ...] | None = None) -> Riccati:
    """The recursion for these dimensions and Jacobian patterns, shared by every model that has them (no OCP data)."""
    return Riccati(N, nx, nu, jit, a_pattern, b_pattern)
