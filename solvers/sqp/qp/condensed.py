"""The subproblem condensed onto the input steps: the states eliminated by the dynamics rows.

With d_{z_0} = b_0 and d_{z_{k+1}} = A_k d_{z_k} + B_k d_{u_k} + b_{k+1}, every step is affine in
the input steps δu = (d_{u_0}, …, d_{u_{N−1}}) (N·nu variables): d = T δu + t, T = ∂d/∂δu
(identity on the input rows, the state sensitivities S_k on the state rows). The QP in δu,

    min  ½ δuᵀ (Tᵀ H T) δu + (Tᵀ(q + H t))ᵀ δu
    s.t. lb_u ≤ δu ≤ ub_u                                       (input bounds: box)
         lb_z − t_z ≤ S δu ≤ ub_z − t_z                          (finite state bounds: dense rows;
                                                                 equality rows where lb_z = ub_z)
         ‖W^{1/2}(r + J_r t) + W^{1/2} J_r T δu‖² ≤ δ   or   gᵀ T δu ≤ h − gᵀ t

is dense, solved by PIQP's dense interface or by Clarabel with dense CSC blocks. Its solution
gives d = T δu + t, the bound and objective-bound multipliers of its rows, and the equality
multipliers y of the sparse QP from the stationarity of its state rows, backwards from N:
y_N = −ρ_{z_N}, y_k = A_kᵀ y_{k+1} − ρ_{z_k}, with ρ the gradient of the rest of the Lagrangian.
The condensing and the expansion are two CasADi functions (condensing.py; compiled C with the backend's
``jit``), O(N²·nx²·nu) with the structural zeros of A_k, B_k (and of the Gauss-Newton H_k) skipped; the dense factorisation is O((N·nu)³): a win for
short horizons (solvers/sqp/solver.py, CONDENSE_MAX_N). A condensed QP that fails other than as infeasible is
solved again in the sparse form (_Fallback). QPSolution.time_s includes the condensing.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dpotrf as _dpotrf

from solvers.sqp.qp.clarabel import ClarabelQP, _settings
from solvers.sqp.qp.condensing import Condensing
from solvers.sqp.qp.pattern import Pattern, QPData, QPSolution, QPStructure, Timer, dense_block
from solvers.sqp.qp.piqp import configure, status_name

__all__ = ["Condensing", "CondensedClarabelQP", "CondensedPiqpQP"]

_EMPTY = np.zeros(0)


class _Fallback:
    """The sparse adapter of the same QP, built on first use: the retry of a condensed QP that failed.

    T grows with the products of the A_k: along unstable dynamics Tᵀ H T is much worse conditioned
    than the sparse KKT system (measured: PIQP's dense solve at its iteration limit on a cold
    authors-lo-section5 LO stage 1, which the sparse solve takes).
    """

    def reset(self) -> None:
        """Forget the solver set up so far (the sparse retry's too): the next solve sets it up afresh."""
        self._solver = None
        if self._sparse is not None:
            self._sparse.reset()

    def _sparse_retry(self, data: QPData, sol: QPSolution) -> QPSolution:
        if sol.success or "INFEASIBLE" in sol.status.upper():
            return sol
        if self._sparse is None:
            self._sparse = self._make_sparse()
        retry = self._sparse.solve(data)
        retry.time_s += sol.time_s
        retry.solver_s += sol.solver_s
        return retry

    def solve(self, data: QPData) -> QPSolution:
        clock = Timer()
        return self._sparse_retry(data, self._solve_condensed(data, self.cond.condense(data), clock))

    def solve_if_convex(self, data: QPData, floor: float | None) -> QPSolution | None:
        """The condensed QP where its Hessian H̄ = Tᵀ H T has Cholesky pivots ≥ ``floor``, else None (nothing solved);
        ``floor`` None: H̄ is known to be (the same blocks as a QP that passed), no test.

        H̄ is the reduced Hessian: where it is positive definite the condensed QP is convex whatever the blocks
        H_k are, so the SQP need not convexify them (solvers/sqp/loop.py, Iteration._solve_reduced). No sparse
        retry: the sparse QP of such blocks need not be convex. None at once where the QP has fixed states (a
        terminal set): its H̄ need be positive definite only on their null space, and was not in about half the
        iterations (measured on paper-lo-terminal and authors-lo-section5), each a condensing spent in vain.
        """
        if self.cond.n_fixed:
            return None
        clock = Timer()
        c = self.cond.condense(data)
        if floor is not None:
            factor, info = _dpotrf(c["H"], lower=1)
            if info != 0 or not factor.diagonal().min() ** 2 >= floor:
                return None
        return self._solve_condensed(data, c, clock)


class CondensedPiqpQP(_Fallback):
    """The condensed subproblem through PIQP's dense interface (linearised objective bounds only)."""

    def __init__(self, s: QPStructure, tol: float, max_iter: int, jit: bool = False) -> None:
        import piqp

        if s.cone_sizes:
            raise ValueError("PIQP takes no cones: linearise the objective bounds")
        self.s, self._piqp, self.tol, self.max_iter = s, piqp, tol, max_iter
        self.cond = Condensing(s, jit)
        self._solver = self._sparse = None

    def _make_sparse(self):
        from solvers.sqp.qp.piqp import PiqpQP

        return PiqpQP(self.s, self.tol, self.max_iter)

    def _args(self, c: dict) -> dict:
        """PIQP's data from the condensed QP: the box as it is, the fixed state rows as A, the others and the
        linear rows as G (copies only where there are rows)."""
        s, nf = self.s, self.cond.n_fixed
        args = dict(P=c["H"], c=c["q"], x_l=c["xl"], x_u=c["xu"])  # H: Fortran order, as PIQP takes it
        if nf:
            args.update(A=np.asfortranarray(c["G"][:nf]), b=c["gl"][:nf])
        G, gl, gu = c["G"][nf:], c["gl"][nf:], c["gu"][nf:]
        if s.n_linear:
            G = np.vstack([G, c["lin_G"]])
            gl = np.concatenate([gl, np.full(s.n_linear, -np.inf)])
            gu = np.concatenate([gu, c["lin_h"]])
        if len(gl):
            args.update(G=np.asfortranarray(G), h_l=gl, h_u=gu)
        return args

    def _solve_condensed(self, data: QPData, c: dict, clock: Timer) -> QPSolution:
        nf = self.cond.n_fixed
        args = self._args(c)
        gl = args.get("h_l", ())
        inside = Timer()
        if self._solver is None:
            solver = configure(self._piqp.DenseSolver(), self.tol, self.max_iter)
            solver.setup(args["P"], args["c"], args.get("A"), args.get("b"), args.get("G"), args.get("h_l"),
                         args.get("h_u"), args["x_l"], args["x_u"])
            self._solver = solver
        else:
            self._solver.update(**args)
        status = self._solver.solve()
        solver_s = inside()
        r = self._solver.result
        ok = status == self._piqp.PIQP_SOLVED
        zg = np.asarray(r.z_u) - np.asarray(r.z_l) if len(gl) else _EMPTY
        nrow = len(self.cond.rows) - nf
        lam_rows = np.concatenate([np.asarray(r.y), zg[:nrow]]) if nf else zg[:nrow]
        du = np.array(r.x)
        d, y, lam_b = self.cond.expand(data, du, np.asarray(r.z_bu) - np.asarray(r.z_bl), lam_rows, zg[nrow:])
        return QPSolution(status_name(status), ok, d, y, lam_b, zg[nrow:].copy(), int(r.info.iter), clock(),
                          solver_s=solver_s)


class CondensedClarabelQP(_Fallback):
    """The condensed subproblem through Clarabel, its dense rows as CSC blocks with every entry kept.

    Rows of A x + s = b: the fixed states (zero cone), input upper and lower bounds (±I), state upper
    and lower bounds (±S), the cones [0; −J_c/t] (scaled to unit radius as in clarabel.py), the linear rows.
    """

    def __init__(self, s: QPStructure, tol: float, max_iter: int, jit: bool = False) -> None:
        import clarabel

        self.s, self._clarabel, self.tol, self.max_iter = s, clarabel, tol, max_iter
        self.cond = cond = Condensing(s, jit)
        nU = cond.nU
        self._ub, self._lb = np.nonzero(cond.ub_u)[0], np.nonzero(cond.lb_u)[0]
        nf = cond.n_fixed
        r, cc = dense_block(0, 0, nf, nU)
        rows, cols = [r], [cc]
        m = nf
        for idx in (self._ub, self._lb):
            rows.append(m + np.arange(len(idx)))
            cols.append(idx)
            m += len(idx)
        # The state rows of each finite side (Clarabel takes no infinite right-hand side).
        lbz, ubz = np.zeros(s.n, bool), np.zeros(s.n, bool)
        lbz[list(s.finite_lb)], ubz[list(s.finite_ub)] = True, True
        self._zu = nf + np.nonzero(ubz[cond.iz][cond.rows[nf:]])[0]
        self._zl = nf + np.nonzero(lbz[cond.iz][cond.rows[nf:]])[0]
        for idx in (self._zu, self._zl):
            r, cc = dense_block(m, 0, len(idx), nU)
            rows.append(r)
            cols.append(cc)
            m += len(idx)
        self.n_ineq = m - nf
        self._cone_rows = []
        for nr, nrN in s.cone_sizes:
            size = s.N * nr + nrN
            r, cc = dense_block(m + 1, 0, size, nU)
            rows.append(r)
            cols.append(cc)
            self._cone_rows.append(m)
            m += 1 + size
        self._lin_row = m
        if s.n_linear:
            r, cc = dense_block(m, 0, s.n_linear, nU)
            rows.append(r)
            cols.append(cc)
            m += s.n_linear
        self.m = m
        self._A = Pattern(np.concatenate(rows), np.concatenate(cols), (m, nU))
        iu, ju = np.triu_indices(nU)
        self._P = Pattern(iu, ju, (nU, nU))
        self._pidx = (iu * nU + ju)[self._P.perm]
        self.cones = [clarabel.ZeroConeT(nf)] if nf else []
        self.cones += [clarabel.NonnegativeConeT(self.n_ineq)] if self.n_ineq else []
        self.cones += [clarabel.SecondOrderConeT(1 + s.N * nr + nrN) for nr, nrN in s.cone_sizes]
        if s.n_linear:
            self.cones.append(clarabel.NonnegativeConeT(s.n_linear))
        self.settings = _settings(clarabel, s, tol, max_iter)
        self._solver = self._robust = self._sparse = None
        self._solved_once = False

    def _make_sparse(self):
        from solvers.sqp.qp.clarabel import ClarabelQP

        return ClarabelQP(self.s, self.tol, self.max_iter)

    def _values(self, c: dict, data: QPData) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        s = self.s
        nf = self.cond.n_fixed
        parts = [c["G"][:nf].ravel(), np.ones(len(self._ub)), -np.ones(len(self._lb)), c["G"][self._zu].ravel(),
                 -c["G"][self._zl].ravel()]
        bparts = [c["gl"][:nf], c["xu"][self._ub], -c["xl"][self._lb], c["gu"][self._zu], -c["gl"][self._zl]]
        for (rc, Jc), t in zip(c["cones"], data.cone_t):
            parts.append(-Jc.ravel() / t)
            bparts += [[1.0], rc / t]
        if s.n_linear:
            parts.append(c["lin_G"].ravel())
            bparts.append(c["lin_h"])
        # H is exactly symmetric (condensing.py): its column-major entries, read without a copy, are its row-major ones.
        return c["H"].ravel(order="F")[self._pidx], c["q"], np.concatenate(parts)[self._A.perm], np.concatenate(bparts)

    def reset(self) -> None:
        _Fallback.reset(self)
        ClarabelQP.reset(self)

    _run = ClarabelQP._run
    _solve_values = ClarabelQP._solve_values

    def _solve_condensed(self, data: QPData, c: dict, clock: Timer) -> QPSolution:
        s = self.s
        P, q, A, b = self._values(c, data)
        self.solver_s = 0.0
        r, status = self._solve_values(P, q, A, b)
        du, z = np.array(r.x), np.array(r.z)
        lam_u = np.zeros(self.cond.nU)
        nf = self.cond.n_fixed
        o = nf
        lam_u[self._ub] += z[o : o + len(self._ub)]
        o += len(self._ub)
        lam_u[self._lb] -= z[o : o + len(self._lb)]
        o += len(self._lb)
        lam_rows = np.zeros(len(self.cond.rows))
        lam_rows[:nf] = z[:nf]
        lam_rows[self._zu] += z[o : o + len(self._zu)]
        o += len(self._zu)
        lam_rows[self._zl] -= z[o : o + len(self._zl)]
        nus = [z[row] / (2.0 * t * t) for row, t in zip(self._cone_rows, data.cone_t)]
        nus = np.array(nus + list(z[self._lin_row : self._lin_row + s.n_linear]))
        d, y, lam_b = self.cond.expand(data, du, lam_u, lam_rows, nus)
        ok = status in ("Solved", "AlmostSolved")
        return QPSolution(status, ok, d, y, lam_b, nus, int(r.iterations), clock(), solver_s=self.solver_s)
