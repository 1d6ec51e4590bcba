"""The same subproblem as a parametrised (DPP) cvxpy problem, built once, then re-solved.

H enters through its stage factors L_k (H_k = L_kᵀ L_k), so that ½‖L_k d_k‖² is DPP.
cvxpy canonicalises it once for the solver named (Clarabel, PIQP, OSQP).
"""

from __future__ import annotations

import warnings

import numpy as np

from solvers.sqp.qp.clarabel import CLARABEL_ACCURACY
from solvers.sqp.qp.pattern import QPData, QPSolution, QPStructure, Timer, failed_solution

OSQP_EPS = 1e-10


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
        cons += self._objective_bounds(d, blocks)
        self._eq = eq
        self.d = d
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        assert self.problem.is_dpp()
        self.solver = solver
        self.kwargs = _cvxpy_settings(solver, tol, max_iter, bool(s.cone_sizes))
        # cvxpy (≥ 1.6) keeps the Clarabel solver between solves and updates it in place, with the
        # equilibration of its first data: a subproblem it then fails (solver_error, measured on LO stage 2
        # of paper-ws in the Theorem 1 cases; solved by a fresh solver) is retried with a solver built
        # afresh (warm_start False), then with Clarabel's default regularisation, as the native adapter does.
        # (PIQP's and OSQP's cached solvers likewise: retried afresh.)
        self.retries = [{**self.kwargs, "warm_start": False}]
        if solver == "CLARABEL":
            self.retries.append({**_cvxpy_settings(solver, tol, max_iter, True), "warm_start": False})

    def _objective_bounds(self, d, blocks: list) -> list:
        """The cones ‖r + J_r d‖ ≤ t and the linear rows gᵀ d ≤ h, with their parameters.

        Each cone as ‖(r + J_r d)/t‖ ≤ 1 (parameters r/t, J_r/t), scaled as clarabel.py scales it: with t
        a parameter, Clarabel failed through cvxpy on a cone subproblem the native adapter solves (paper-lo
        stage 2 from the stage-1 optimum, the second iteration).
        """
        cp, s = self._cp, self.s
        cons = []
        self.cone = []
        for nr, nrN in s.cone_sizes:
            r, t = cp.Parameter(s.N * nr + nrN), 1.0
            J = [cp.Parameter((nr, s.nv)) for _ in range(s.N)] + [cp.Parameter((nrN, s.nx))]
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
        return cons

    def _set_parameters(self, data: QPData) -> None:
        s = self.s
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
            r.value = rv / tv
            for k in range(s.N):
                J[k].value = Jv[k] / tv
            J[s.N].value = JNv / tv
        for i, (g, h, _) in enumerate(self.lin):
            g.value, h.value = data.lin_g[i], data.lin_h[i]

    def reset(self) -> None:
        """Nothing: the cvxpy problem is built once, and what the solver keeps between calls is cvxpy's."""

    def solve(self, data: QPData) -> QPSolution:
        s, clock = self.s, Timer()
        self._set_parameters(data)
        cp = self._cp
        error = None
        solver_s = 0.0  # the solve times the solver reports to cvxpy (NaN where one reports none)
        for kwargs in [self.kwargs, *self.retries]:
            try:
                with warnings.catch_warnings():  # "solution may be inaccurate" is in the status returned below
                    warnings.simplefilter("ignore", UserWarning)
                    self.problem.solve(solver=self.solver, **kwargs)
            except cp.error.SolverError as exc:
                error = f"solver_error: {exc}".splitlines()[0]
                continue
            reported = self.problem.solver_stats.solve_time
            solver_s += float("nan") if reported is None else float(reported)
            error = None
            if self.problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and self.d.value is not None:
                break
        if error is not None:
            return failed_solution(s, error, clock())
        status = self.problem.status
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.d.value is None:
            return failed_solution(s, status, clock())
        y = np.concatenate([np.atleast_1d(c.dual_value) for c in self._eq])
        lam_b = np.zeros(s.n)
        if self._ub_con is not None:
            lam_b[list(s.finite_ub)] += self._ub_con.dual_value
        if self._lb_con is not None:
            lam_b[list(s.finite_lb)] -= self._lb_con.dual_value
        nus = [float(np.atleast_1d(con.dual_value[0])[0]) / (2.0 * t * t)
               for (_, _, _, con), t in zip(self.cone, data.cone_t)]
        nus += [float(con.dual_value) for _, _, con in self.lin]
        iters = self.problem.solver_stats.num_iters
        return QPSolution(status, True, np.array(self.d.value), y, lam_b, np.array(nus),
                          int(iters or 0), clock(), solver_s=solver_s)


def _cvxpy_settings(solver: str, tol: float, max_iter: int, cone: bool) -> dict:
    if solver == "CLARABEL":
        return {"tol_gap_abs": tol, "tol_gap_rel": tol, "tol_feas": tol, "tol_ktratio": max(tol, 1e-10),
                "max_iter": max_iter, "presolve_enable": False, **({} if cone else CLARABEL_ACCURACY)}
    if solver == "PIQP":
        # compute_timings: without it PIQP's run_time, the solve time cvxpy reports, is 0
        return {"eps_abs": tol, "eps_rel": tol, "max_iter": max_iter, "compute_timings": True}
    if solver == "OSQP":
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
