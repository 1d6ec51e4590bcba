"""The subproblem's data and its fixed sparsity: structure, values, solution, CSC patterns.

The pattern depends on the dimensions and the finite bounds only (QPStructure); the
values of one subproblem come as dense stage blocks (QPData) and are scattered into the
fixed CSC order of each solver with the permutations precomputed here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class QPStructure:
    """What fixes the sparsity pattern of the subproblem."""

    N: int
    nx: int
    nu: int
    finite_lb: tuple[int, ...]  # indices of d with a finite lower bound
    finite_ub: tuple[int, ...]
    cone_sizes: tuple[tuple[int, int], ...] = ()  # (nr stage, nr terminal) per cone-bounded objective
    n_linear: int = 0  # linearised objective bounds
    fixed: tuple[int, ...] = ()  # indices of d whose bounds are equal (a terminal set z_N = z̄): rows of the condensed QP
    # Structural nonzeros of A_k and B_k (row-major flat indices; None: dense), the dynamics' Jacobian sparsity:
    # the condensing skips the products with its zeros (entries outside are taken as zero).
    a_pattern: tuple[int, ...] | None = None
    b_pattern: tuple[int, ...] | None = None
    # Structural nonzeros of H_k and H_N where they are fixed (the Gauss-Newton Hessian; symmetric patterns), or None.
    h_pattern: tuple[int, ...] | None = None
    hn_pattern: tuple[int, ...] | None = None

    @property
    def nv(self) -> int:
        return self.nx + self.nu

    @property
    def n(self) -> int:
        return self.N * self.nv + self.nx

    @property
    def n_eq(self) -> int:
        return (self.N + 1) * self.nx


@dataclass
class QPData:
    """Numerical values of one subproblem (dense stage blocks)."""

    H: np.ndarray  # (N, nv, nv) stage blocks, symmetric positive semidefinite
    HN: np.ndarray  # (nx, nx)
    q: np.ndarray  # (n,)
    A: np.ndarray  # (N, nx, nx) ∂F/∂z
    B: np.ndarray  # (N, nx, nu) ∂F/∂u
    b: np.ndarray  # (n_eq,)
    lb: np.ndarray  # (n,) bounds on d, ±inf where none
    ub: np.ndarray
    # Cone-bounded objectives: W^{1/2} r (stacked stages then terminal), W^{1/2} J_r blocks, √δ.
    cone_r: list[np.ndarray] = field(default_factory=list)
    cone_J: list[np.ndarray] = field(default_factory=list)  # (N, nr, nv)
    cone_JN: list[np.ndarray] = field(default_factory=list)  # (nrN, nx)
    cone_t: list[float] = field(default_factory=list)
    lin_g: np.ndarray | None = None  # (n_linear, n) gradients
    lin_h: np.ndarray | None = None  # (n_linear,) δ − J


@dataclass
class QPSolution:
    status: str
    success: bool
    d: np.ndarray
    y: np.ndarray  # equality multipliers
    lam_b: np.ndarray  # bound multipliers on d, > 0 at the upper bound
    nu: np.ndarray  # objective-bound multipliers, cones first then linear rows
    iterations: int
    time_s: float  # the adapter's whole solve (condensing and expansion included)
    # Elastic QP only: which equality rows (n_eq,) and objective bounds keep a slack, whose multipliers are the
    # penalty's (|y| = μ), not estimates of the problem's.
    loose_rows: np.ndarray | None = None
    loose_bounds: np.ndarray | None = None
    solver_s: float = 0.0  # inside the QP solver's own calls (its setup or update, and its solve)


def structural(M: ca.SX, nonzeros: tuple[int, ...] | None) -> ca.SX:
    """M with structural zeros outside ``nonzeros`` (row-major flat indices, as QPStructure.a_pattern; None: M)."""
    if nonzeros is None:
        return M
    rows, cols = np.divmod(np.array(nonzeros, dtype=int), M.shape[1])
    return ca.project(M, ca.Sparsity.triplet(M.shape[0], M.shape[1], rows.tolist(), cols.tolist()))


def failed_solution(s: QPStructure, status: str, elapsed: float) -> QPSolution:
    nb = len(s.cone_sizes) + s.n_linear
    return QPSolution(status, False, np.zeros(s.n), np.zeros(s.n_eq), np.zeros(s.n), np.zeros(nb), 0, elapsed)


class Timer:
    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0


class Pattern:
    """A CSC pattern from COO triplets; values in COO order are permuted into CSC order."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> None:
        order = np.lexsort((rows, cols))
        self.perm = order
        self.indices = rows[order].astype(np.int64)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=shape[1]))]).astype(np.int64)
        self.shape = shape

    def matrix(self, coo_values: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((coo_values[self.perm], self.indices.copy(), self.indptr.copy()), shape=self.shape)


def dense_block(r0: int, c0: int, nr: int, nc: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-major triplet positions of a dense nr × nc block at (r0, c0)."""
    r, c = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
    return (r0 + r).ravel(), (c0 + c).ravel()


def hessian_triplets(s: QPStructure) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Upper triangle of the block-diagonal H; the third array picks the values from (H.ravel(), HN.ravel())."""
    rows, cols, src = [], [], []
    iu, ju = np.triu_indices(s.nv)
    for k in range(s.N):
        rows.append(k * s.nv + iu)
        cols.append(k * s.nv + ju)
        src.append(k * s.nv * s.nv + iu * s.nv + ju)
    iN, jN = np.triu_indices(s.nx)
    rows.append(s.N * s.nv + iN)
    cols.append(s.N * s.nv + jN)
    src.append(s.N * s.nv * s.nv + iN * s.nx + jN)
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(src)


def dynamics_triplets(s: QPStructure) -> tuple[list, list, int]:
    """(rows, cols) of the blocks I (z_0), then per stage: −A_k, −B_k, +I; values in that order."""
    rows, cols = [], []
    eye = np.arange(s.nx)
    rows.append(eye)
    cols.append(eye)
    for k in range(s.N):
        r0, c0 = (k + 1) * s.nx, k * s.nv
        for block in (dense_block(r0, c0, s.nx, s.nx), dense_block(r0, c0 + s.nx, s.nx, s.nu)):
            rows.append(block[0])
            cols.append(block[1])
        rows.append(r0 + eye)
        cols.append((k + 1) * s.nv + eye)
    return rows, cols, s.n_eq


def dynamics_source(s: QPStructure, one: int) -> np.ndarray:
    """For the triplets of dynamics_triplets: indices into (−A.ravel(), −B.ravel(), …), ``one`` the index of 1."""
    nA, nB = s.nx * s.nx, s.nx * s.nu
    ones = np.full(s.nx, one)
    parts = [ones]
    for k in range(s.N):
        parts += [k * nA + np.arange(nA), s.N * nA + k * nB + np.arange(nB), ones]
    return np.concatenate(parts)


def cone_triplets(s: QPStructure, row0: int, nr: int, nrN: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of −W^{1/2} J_r below the cone's first (t) row, stage blocks then the terminal block."""
    rows, cols = [], []
    for k in range(s.N):
        r, c = dense_block(row0 + 1 + k * nr, k * s.nv, nr, s.nv)
        rows.append(r)
        cols.append(c)
    r, c = dense_block(row0 + 1 + s.N * nr, s.N * s.nv, nrN, s.nx)
    rows.append(r)
    cols.append(c)
    return np.concatenate(rows), np.concatenate(cols)
