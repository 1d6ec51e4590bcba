"""The SQP subproblem and the solvers that take it: native Clarabel, native PIQP, cvxpy.

One step d = Δw of w = (z_0, u_0, …, z_{N−1}, u_{N−1}, z_N) solves

    min  ½ dᵀ H d + qᵀ d
    s.t. d_{z_0} = b_0,   d_{z_{k+1}} − A_k d_{z_k} − B_k d_{u_k} = b_{k+1}      (multipliers y)
         lb ≤ d ≤ ub                                                         (λ_b = λ⁺ − λ⁻)
         ‖W^{1/2}(r + J_r d)‖² ≤ δ   (cone)   or   J + ∇Jᵀ d ≤ δ   (linear)       (ν)

with H block-diagonal by stage. Every multiplier is that of L = f + yᵀ(…) + λ_bᵀ(…) + ν(…),
the sign convention of the SolveResult. The sparsity pattern is fixed by the problem's
dimensions and its finite bounds: each solver is set up once and then only receives
new values (scattered into the fixed CSC order with precomputed permutations).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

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
    time_s: float


# -- sparsity patterns ------------------------------------------------------------------
class _Pattern:
    """A CSC pattern from COO triplets; values in COO order are permuted into CSC order."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> None:
        order = np.lexsort((rows, cols))
        self.perm = order
        self.indices = rows[order].astype(np.int64)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=shape[1]))]).astype(np.int64)
        self.shape = shape

    def matrix(self, coo_values: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((coo_values[self.perm], self.indices.copy(), self.indptr.copy()), shape=self.shape)


def _dense_block(r0: int, c0: int, nr: int, nc: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-major triplet positions of a dense nr × nc block at (r0, c0)."""
    r, c = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
    return (r0 + r).ravel(), (c0 + c).ravel()


def _hessian_triplets(s: QPStructure) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def _dynamics_triplets(s: QPStructure) -> tuple[list, list, int]:
    """(rows, cols) of the blocks I (z_0), then per stage: −A_k, −B_k, +I; values in that order."""
    rows, cols = [], []
    eye = np.arange(s.nx)
    rows.append(eye)
    cols.append(eye)
    for k in range(s.N):
        r0, c0 = (k + 1) * s.nx, k * s.nv
        for block in (_dense_block(r0, c0, s.nx, s.nx), _dense_block(r0, c0 + s.nx, s.nx, s.nu)):
            rows.append(block[0])
            cols.append(block[1])
        rows.append(r0 + eye)
        cols.append((k + 1) * s.nv + eye)
    return rows, cols, s.n_eq


def _dynamics_source(s: QPStructure, one: int) -> np.ndarray:
    """For the triplets of _dynamics_triplets: indices into (−A.ravel(), −B.ravel(), …), ``one`` the index of 1."""
    nA, nB = s.nx * s.nx, s.nx * s.nu
    ones = np.full(s.nx, one)
    parts = [ones]
    for k in range(s.N):
        parts += [k * nA + np.arange(nA), s.N * nA + k * nB + np.arange(nB), ones]
    return np.concatenate(parts)


def _cone_triplets(s: QPStructure, row0: int, nr: int, nrN: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of −W^{1/2} J_r below the cone's first (t) row, stage blocks then the terminal block."""
    rows, cols = [], []
    for k in range(s.N):
        r, c = _dense_block(row0 + 1 + k * nr, k * s.nv, nr, s.nv)
        rows.append(r)
        cols.append(c)
    r, c = _dense_block(row0 + 1 + s.N * nr, s.N * s.nv, nrN, s.nx)
    rows.append(r)
    cols.append(c)
    return np.concatenate(rows), np.concatenate(cols)


class _Timer:
    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0


CLARABEL_ACCURACY = {"static_regularization_constant": 1e-11, "iterative_refinement_reltol": 1e-14,
                     "iterative_refinement_abstol": 1e-14, "iterative_refinement_max_iter": 30}


# -- native Clarabel ----------------------------------------------------------------------
class ClarabelQP:
    """Clarabel's native API: A x + s = b, s ∈ {0}ᵐ × ℝ₊ᵖ × SOC…; updated in place between solves."""

    def __init__(self, s: QPStructure, tol: float, max_iter: int) -> None:
        import clarabel

        self.s, self._clarabel = s, clarabel
        pr, pc, self._psrc = _hessian_triplets(s)
        self._P = _Pattern(pr, pc, (s.n, s.n))
        rows, cols, m = _dynamics_triplets(s)
        self._lb, self._ub = np.array(s.finite_lb, dtype=int), np.array(s.finite_ub, dtype=int)
        rows.append(m + np.arange(len(self._ub)))
        cols.append(self._ub)
        m += len(self._ub)
        rows.append(m + np.arange(len(self._lb)))
        cols.append(self._lb)
        m += len(self._lb)
        self._cone_rows = []
        for nr, nrN in s.cone_sizes:
            r, c = _cone_triplets(s, m, nr, nrN)
            rows.append(r)
            cols.append(c)
            self._cone_rows.append(m)
            m += 1 + s.N * nr + nrN
        self._lin_row = m
        for _ in range(s.n_linear):
            rows.append(np.full(s.n, m))
            cols.append(np.arange(s.n))
            m += 1
        self.m = m
        self._A = _Pattern(np.concatenate(rows), np.concatenate(cols), (m, s.n))
        # Values come from one vector (−A, −B, 1, −1, cone blocks, linear rows): one gather per solve.
        nAB = s.N * s.nx * s.nv
        src = [_dynamics_source(s, nAB), np.full(len(self._ub), nAB), np.full(len(self._lb), nAB + 1)]
        offset = nAB + 2
        for nr, nrN in s.cone_sizes:
            size = s.N * nr * s.nv + nrN * s.nx
            src.append(offset + np.arange(size))
            offset += size
        src.append(offset + np.arange(s.n_linear * s.n))
        self._aidx = np.concatenate(src)[self._A.perm]
        self._pidx = self._psrc[self._P.perm]
        nb = len(self._ub) + len(self._lb)
        self.cones = [clarabel.ZeroConeT(s.n_eq)] + ([clarabel.NonnegativeConeT(nb)] if nb else [])
        self.cones += [clarabel.SecondOrderConeT(1 + s.N * nr + nrN) for nr, nrN in s.cone_sizes]
        if s.n_linear:
            self.cones.append(clarabel.NonnegativeConeT(s.n_linear))
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False  # a presolved (reduced) problem could not be updated in place
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
        settings.tol_ktratio = max(tol, 1e-10)
        settings.max_iter = max_iter
        # The subproblems are ill-conditioned (multipliers up to ~1e5): less regularisation and more
        # refinement keep the steps accurate enough for the outer iteration to converge (with a cone,
        # less regularisation stalls the interior point: the defaults stay).
        for key, value in ({} if s.cone_sizes else CLARABEL_ACCURACY).items():
            setattr(settings, key, value)
        self.settings = settings
        self._solver = None

    def _values(self, data: QPData) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        s = self.s
        Pv = np.concatenate([data.H.ravel(), data.HN.ravel()])[self._pidx]
        parts = [-data.A.ravel(), -data.B.ravel(), [1.0, -1.0]]
        bparts = [data.b, data.ub[self._ub], -data.lb[self._lb]]
        for r, J, JN, t in zip(data.cone_r, data.cone_J, data.cone_JN, data.cone_t):
            # ‖v‖ ≤ t as ‖v/t‖ ≤ 1: the cone scaled to unit radius (its dual scales by t).
            parts += [-J.ravel() / t, -JN.ravel() / t]
            bparts += [[1.0], r / t]
        if s.n_linear:
            parts.append(data.lin_g.ravel())
            bparts.append(data.lin_h)
        return Pv, data.q, np.concatenate(parts)[self._aidx], np.concatenate(bparts)

    def solve(self, data: QPData) -> QPSolution:
        s, clock = self.s, _Timer()
        P, q, A, b = self._values(data)
        if self._solver is None:
            Pm = sp.csc_matrix((P, self._P.indices, self._P.indptr), shape=self._P.shape)
            Am = sp.csc_matrix((A, self._A.indices, self._A.indptr), shape=self._A.shape)
            self._solver = self._clarabel.DefaultSolver(Pm, q, Am, b, self.cones, self.settings)
        else:
            self._solver.update(P=P, q=q, A=A, b=b)
        r = self._solver.solve()
        status = str(r.status)
        x, z = np.array(r.x), np.array(r.z)
        lam_b = np.zeros(s.n)
        nb = s.n_eq
        lam_b[self._ub] += z[nb : nb + len(self._ub)]
        nb += len(self._ub)
        lam_b[self._lb] -= z[nb : nb + len(self._lb)]
        # The cone's dual (z_t, z_v) ∈ SOC, z_v = −κ v at ‖v‖ = t: the multiplier of ‖v‖² ≤ t² is κ/2 = z_t/(2t);
        # with the cone scaled by 1/t, z_t is t times larger.
        nus = [z[row] / (2.0 * t * t) for row, t in zip(self._cone_rows, data.cone_t)]
        nus += list(z[self._lin_row : self._lin_row + s.n_linear])
        ok = status in ("Solved", "AlmostSolved")
        return QPSolution(status, ok, x, z[: s.n_eq].copy(), lam_b, np.array(nus), int(r.iterations), clock())


# -- native PIQP --------------------------------------------------------------------------
class PiqpQP:
    """PIQP's sparse API: A x = b, h_l ≤ G x ≤ h_u, x_l ≤ x ≤ x_u; no cones (objective bounds linearised)."""

    def __init__(self, s: QPStructure, tol: float, max_iter: int) -> None:
        import piqp

        if s.cone_sizes:
            raise ValueError("PIQP takes no cones: linearise the objective bounds")
        self.s, self._piqp = s, piqp
        pr, pc, self._psrc = _hessian_triplets(s)
        self._P = _Pattern(pr, pc, (s.n, s.n))
        rows, cols, m = _dynamics_triplets(s)
        self._A = _Pattern(np.concatenate(rows), np.concatenate(cols), (m, s.n))
        self._aidx = _dynamics_source(s, s.N * s.nx * s.nv)[self._A.perm]
        self._pidx = self._psrc[self._P.perm]
        self._solver = None
        self.tol, self.max_iter = tol, max_iter

    def solve(self, data: QPData) -> QPSolution:
        s, clock = self.s, _Timer()
        Pv = np.concatenate([data.H.ravel(), data.HN.ravel()])[self._pidx]
        Av = np.concatenate([-data.A.ravel(), -data.B.ravel(), [1.0]])[self._aidx]
        if self._solver is None:
            solver = self._piqp.SparseSolver()
            st = solver.settings
            st.verbose = False
            st.eps_abs = st.eps_rel = self.tol
            st.eps_duality_gap_abs = st.eps_duality_gap_rel = self.tol
            st.max_iter = self.max_iter
            self._Pm = sp.csc_matrix((Pv, self._P.indices, self._P.indptr), shape=self._P.shape)
            self._Am = sp.csc_matrix((Av, self._A.indices, self._A.indptr), shape=self._A.shape)
            G = None
            if s.n_linear:  # dense rows, zeros kept: the pattern must not depend on the values
                r, c = _dense_block(0, 0, s.n_linear, s.n)
                self._Gp = _Pattern(r, c, (s.n_linear, s.n))
                G = self._Gp.matrix(data.lin_g.ravel())
            hl = np.full(s.n_linear, -np.inf) if s.n_linear else None
            solver.setup(self._Pm, data.q, self._Am, data.b, G, hl, data.lin_h if s.n_linear else None,
                         data.lb, data.ub)
            self._G = G
            self._solver = solver
        else:
            self._Pm.data[:] = Pv
            self._Am.data[:] = Av
            kw = {}
            if s.n_linear:
                self._G.data[:] = data.lin_g.ravel()[self._Gp.perm]
                kw = {"G": self._G, "h_u": data.lin_h}
            self._solver.update(P=self._Pm, c=data.q, A=self._Am, b=data.b, x_l=data.lb, x_u=data.ub, **kw)
        status = self._solver.solve()
        r = self._solver.result
        ok = status == self._piqp.PIQP_SOLVED
        nus = np.asarray(r.z_u) - np.asarray(r.z_l) if s.n_linear else np.array([])
        return QPSolution(str(status).removeprefix("Status."), ok, np.array(r.x), np.array(r.y),
                          np.asarray(r.z_bu) - np.asarray(r.z_bl), nus, int(r.info.iter), clock())


# -- cvxpy ----------------------------------------------------------------------------------
class CvxpyQP:
    """The same subproblem as a parametrised (DPP) cvxpy problem, built once, then re-solved.

    H enters through its stage factors L_k (H_k = L_kᵀ L_k), so that ½‖L_k d_k‖² is DPP.
    """

    def __init__(self, s: QPStructure, solver: str, tol: float, max_iter: int) -> None:
        import cvxpy as cp

        self.s, self._cp = s, cp
        nv, nx, nu, N = s.nv, s.nx, s.nu, s.N
        d = cp.Variable(s.n)
        blocks = [d[k * nv : (k + 1) * nv] for k in range(N)] + [d[N * nv :]]
        self.L = [cp.Parameter((nv, nv)) for _ in range(N)] + [cp.Parameter((nx, nx))]
        self.q = cp.Parameter(s.n)
        self.A = [cp.Parameter((nx, nx)) for _ in range(N)]
        self.B = [cp.Parameter((nx, nu)) for _ in range(N)]
        self.b = cp.Parameter(s.n_eq)
        lbi, ubi = list(s.finite_lb), list(s.finite_ub)
        self.lb, self.ub = cp.Parameter(len(lbi)), cp.Parameter(len(ubi))
        cost = 0.5 * sum(cp.sum_squares(L @ x) for L, x in zip(self.L, blocks)) + self.q @ d
        eq = [d[:nx] == self.b[:nx]]
        for k in range(N):
            z, u, zn = blocks[k][:nx], blocks[k][nx:], blocks[k + 1][:nx]
            eq.append(zn - self.A[k] @ z - self.B[k] @ u == self.b[(k + 1) * nx : (k + 2) * nx])
        cons = list(eq)
        self._ub_con = d[ubi] <= self.ub if ubi else None
        self._lb_con = d[lbi] >= self.lb if lbi else None
        cons += [c for c in (self._ub_con, self._lb_con) if c is not None]
        self.cone = []
        for nr, nrN in s.cone_sizes:
            r, t = cp.Parameter(N * nr + nrN), cp.Parameter(nonneg=True)
            J = [cp.Parameter((nr, nv)) for _ in range(N)] + [cp.Parameter((nrN, nx))]
            v = r + cp.hstack([Jk @ x for Jk, x in zip(J, blocks)])
            con = cp.SOC(t, v)
            cons.append(con)
            self.cone.append((r, J, t, con))
        self.lin = []
        for _ in range(s.n_linear):
            g, h = cp.Parameter(s.n), cp.Parameter()
            con = g @ d <= h
            cons.append(con)
            self.lin.append((g, h, con))
        self._eq = eq
        self.d = d
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        assert self.problem.is_dpp()
        self.solver = solver
        self.kwargs = _cvxpy_settings(solver, tol, max_iter, bool(s.cone_sizes))

    def solve(self, data: QPData) -> QPSolution:
        s, clock = self.s, _Timer()
        for k, L in enumerate(factor_blocks(data.H, data.HN)):
            self.L[k].value = L
        self.q.value = data.q
        for k in range(s.N):
            self.A[k].value = data.A[k]
            self.B[k].value = data.B[k]
        self.b.value = data.b
        if self._ub_con is not None:
            self.ub.value = data.ub[list(s.finite_ub)]
        if self._lb_con is not None:
            self.lb.value = data.lb[list(s.finite_lb)]
        for (r, J, t, _), rv, Jv, JNv, tv in zip(self.cone, data.cone_r, data.cone_J, data.cone_JN, data.cone_t):
            r.value, t.value = rv, tv
            for k in range(s.N):
                J[k].value = Jv[k]
            J[s.N].value = JNv
        for i, (g, h, _) in enumerate(self.lin):
            g.value, h.value = data.lin_g[i], data.lin_h[i]
        cp = self._cp
        try:
            with warnings.catch_warnings():  # "solution may be inaccurate" is in the status returned below
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(solver=self.solver, **self.kwargs)
        except cp.error.SolverError as exc:
            return _failed_solution(s, f"solver_error: {exc}".splitlines()[0], clock())
        status = self.problem.status
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.d.value is None:
            return _failed_solution(s, status, clock())

        y = np.concatenate([np.atleast_1d(c.dual_value) for c in self._eq])
        lam_b = np.zeros(s.n)
        if self._ub_con is not None:
            lam_b[list(s.finite_ub)] += self._ub_con.dual_value
        if self._lb_con is not None:
            lam_b[list(s.finite_lb)] -= self._lb_con.dual_value
        nus = [float(np.atleast_1d(con.dual_value[0])[0]) / (2.0 * t)
               for (_, _, _, con), t in zip(self.cone, data.cone_t)]
        nus += [float(con.dual_value) for _, _, con in self.lin]
        iters = self.problem.solver_stats.num_iters
        return QPSolution(status, True, np.array(self.d.value), y, lam_b, np.array(nus),
                          int(iters or 0), clock())


def _failed_solution(s: QPStructure, status: str, elapsed: float) -> QPSolution:
    nb = len(s.cone_sizes) + s.n_linear
    return QPSolution(status, False, np.zeros(s.n), np.zeros(s.n_eq), np.zeros(s.n), np.zeros(nb), 0, elapsed)


OSQP_EPS = 1e-10


def _cvxpy_settings(solver: str, tol: float, max_iter: int, cone: bool) -> dict:
    if solver == "CLARABEL":
        return {"tol_gap_abs": tol, "tol_gap_rel": tol, "tol_feas": tol, "tol_ktratio": max(tol, 1e-10),
                "max_iter": max_iter, "presolve_enable": False, **({} if cone else CLARABEL_ACCURACY)}
    if solver == "PIQP":
        return {"eps_abs": tol, "eps_rel": tol, "max_iter": max_iter}
    if solver == "OSQP":
        # A first-order method: its tolerances are not those of an interior point; polish recovers the active set.
        # A first-order method: on these ill-conditioned subproblems the interior-point tolerances
        # take 1e4–1e5 ADMM iterations, or more than max_iter (a failed QP); polishing on the
        # identified active set recovers the accuracy where it gets there.
        return {"eps_abs": max(tol, OSQP_EPS), "eps_rel": max(tol, OSQP_EPS), "max_iter": 50_000, "polish": True,
                "polish_refine_iter": 10, "warm_start": True}
    raise ValueError(solver)


def factor_blocks(H: np.ndarray, HN: np.ndarray) -> list[np.ndarray]:
    """L_k with L_kᵀ L_k = H_k for PSD blocks (through the eigendecomposition)."""
    out = []
    for M in list(H) + [HN]:
        w, V = np.linalg.eigh(0.5 * (M + M.T))
        out.append(np.sqrt(np.maximum(w, 0.0))[:, None] * V.T)
    return out


def make_qp(kind: str, s: QPStructure, tol: float, max_iter: int):
    """The QP solver object for a backend name ("clarabel", "piqp", "cvxpy-<solver>")."""
    if kind == "clarabel":
        return ClarabelQP(s, tol, max_iter)
    if kind == "piqp":
        return PiqpQP(s, tol, max_iter)
    if kind.startswith("cvxpy-"):
        return CvxpyQP(s, kind.removeprefix("cvxpy-").upper(), tol, max_iter)
    raise ValueError(f"unknown QP solver {kind!r}")
