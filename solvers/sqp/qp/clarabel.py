"""The subproblem through Clarabel's native API: A x + s = b, s ∈ {0}ᵐ × ℝ₊ᵖ × SOC…

Built once per pattern, then updated in place between solves. An objective bound is
either the second-order cone ‖W^{1/2}(r + J_r d)‖ ≤ √δ or a linear row.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from solvers.sqp.qp.pattern import (
    Pattern, QPData, QPSolution, QPStructure, Timer, cone_triplets, dynamics_source, dynamics_triplets,
    hessian_triplets,
)

RETRY = ("NumericalError", "InsufficientProgress")
CLARABEL_ACCURACY = {"static_regularization_constant": 1e-11, "iterative_refinement_reltol": 1e-14,
                     "iterative_refinement_abstol": 1e-14, "iterative_refinement_max_iter": 30}


class ClarabelQP:
    """Clarabel's native API: A x + s = b, s ∈ {0}ᵐ × ℝ₊ᵖ × SOC…; updated in place between solves."""

    def __init__(self, s: QPStructure, tol: float, max_iter: int) -> None:
        import clarabel

        self.s, self._clarabel = s, clarabel
        pr, pc, self._psrc = hessian_triplets(s)
        self._P = Pattern(pr, pc, (s.n, s.n))
        self._lb, self._ub = np.array(s.finite_lb, dtype=int), np.array(s.finite_ub, dtype=int)
        rows, cols = self._constraint_triplets()
        self._A = Pattern(np.concatenate(rows), np.concatenate(cols), (self.m, s.n))
        self._aidx = self._value_sources()[self._A.perm]
        self._pidx = self._psrc[self._P.perm]
        nb = len(self._ub) + len(self._lb)
        self.cones = [clarabel.ZeroConeT(s.n_eq)] + ([clarabel.NonnegativeConeT(nb)] if nb else [])
        self.cones += [clarabel.SecondOrderConeT(1 + s.N * nr + nrN) for nr, nrN in s.cone_sizes]
        if s.n_linear:
            self.cones.append(clarabel.NonnegativeConeT(s.n_linear))
        self.settings = _settings(clarabel, s, tol, max_iter)
        self.tol, self.max_iter = tol, max_iter
        self._solver = None
        self._solved_once = False
        self._robust = None  # the same pattern with Clarabel's default regularisation: the retry on NumericalError

    def _constraint_triplets(self) -> tuple[list, list]:
        """Rows of A: dynamics, upper bounds, lower bounds, the cones, the linear rows (sets m and the row offsets)."""
        s = self.s
        rows, cols, m = dynamics_triplets(s)
        rows.append(m + np.arange(len(self._ub)))
        cols.append(self._ub)
        m += len(self._ub)
        rows.append(m + np.arange(len(self._lb)))
        cols.append(self._lb)
        m += len(self._lb)
        self._cone_rows = []
        for nr, nrN in s.cone_sizes:
            r, c = cone_triplets(s, m, nr, nrN)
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
        return rows, cols

    def _value_sources(self) -> np.ndarray:
        """Indices of A's values in (−A, −B, 1, −1, cone blocks, linear rows): one gather per solve."""
        s = self.s
        nAB = s.N * s.nx * s.nv
        src = [dynamics_source(s, nAB), np.full(len(self._ub), nAB), np.full(len(self._lb), nAB + 1)]
        offset = nAB + 2
        for nr, nrN in s.cone_sizes:
            size = s.N * nr * s.nv + nrN * s.nx
            src.append(offset + np.arange(size))
            offset += size
        src.append(offset + np.arange(s.n_linear * s.n))
        return np.concatenate(src)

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

    def _run(self, which: str, settings, P, q, A, b):
        """Clarabel built (or updated in place) and solved; its time added to ``solver_s``."""
        solver = getattr(self, which)
        if solver is None:
            Pm = sp.csc_matrix((P, self._P.indices, self._P.indptr), shape=self._P.shape)
            Am = sp.csc_matrix((A, self._A.indices, self._A.indptr), shape=self._A.shape)
            inside = Timer()
            solver = self._clarabel.DefaultSolver(Pm, q, Am, b, self.cones, settings)
            setattr(self, which, solver)
        else:
            inside = Timer()
            solver.update(P=P, q=q, A=A, b=b)
        r = solver.solve()
        self.solver_s += inside()
        return r

    def _solve_values(self, P, q, A, b):
        """Clarabel on the QP's values, with its two retries: (result, status)."""
        s = self.s
        r = self._run("_solver", self.settings, P, q, A, b)
        status = str(r.status)
        if status != "Solved" and self._solved_once and not (s.cone_sizes and status == "AlmostSolved"):
            # Updated in place, the solver keeps the equilibration of the data it was built with; once the
            # subproblems' scaling has moved away from it (Riccati-transformed blocks after mirrored ones,
            # N = 80: AlmostSolved on every QP, the SQP stalled at KKT 2e-3) a solver built afresh on this
            # data solves it (measured: Solved in 16 iterations). It replaces the old one. Not for an
            # AlmostSolved cone QP: in LO stage 2's cone phase most end so, and built afresh they ended so
            # again in 244 of 260 (paper-lo, 30 steps), the retries 5.9 s of the 9 s in Clarabel.
            self._solver = None
            r = self._run("_solver", self.settings, P, q, A, b)
            status = str(r.status)
        self._solved_once = True
        if status in RETRY and not s.cone_sizes:
            # The low regularisation that keeps the steps accurate can break the factorisation of an
            # ill-conditioned KKT system (Riccati-transformed blocks, measured: NumericalError on 53 of
            # 100 subproblems of one cold LO stage 1): the same QP with Clarabel's default regularisation.
            r = self._run("_robust", _settings(self._clarabel, s, self.tol, self.max_iter, accurate=False), P, q, A, b)
            status = str(r.status)
        return r, status

    def reset(self) -> None:
        """Forget the solvers built so far (their equilibration): the next solve builds afresh."""
        self._solver = self._robust = None
        self._solved_once = False

    def solve(self, data: QPData) -> QPSolution:
        s, clock = self.s, Timer()
        P, q, A, b = self._values(data)
        self.solver_s = 0.0
        r, status = self._solve_values(P, q, A, b)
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
        return QPSolution(status, ok, x, z[: s.n_eq].copy(), lam_b, np.array(nus), int(r.iterations), clock(),
                          solver_s=self.solver_s)


def _settings(clarabel, s: QPStructure, tol: float, max_iter: int, accurate: bool = True):
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False  # a presolved (reduced) problem could not be updated in place
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    settings.tol_ktratio = max(tol, 1e-10)
    settings.max_iter = max_iter
    # The subproblems are ill-conditioned (multipliers up to ~1e5): less regularisation and more
    # refinement keep the steps accurate enough for the outer iteration to converge (with a cone,
    # less regularisation stalls the interior point: the defaults stay).
    for key, value in ({} if s.cone_sizes or not accurate else CLARABEL_ACCURACY).items():
        setattr(settings, key, value)
    return settings
