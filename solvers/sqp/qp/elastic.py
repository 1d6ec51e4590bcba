"""The elastic (Sℓ1QP) subproblem: the QP with ℓ1-penalised slacks on the constraints that can be infeasible.

A subproblem whose linearisation has no feasible point (a terminal set z_N = z̄ out of the
linearised reach under the input bounds, a linearised J_j ≤ δ_j that the model cannot meet)
is replaced by the QP of Fletcher's Sℓ1QP:

    min  ½ dᵀ H d + qᵀ d + μ Σ_k 1ᵀ(p_k + m_k) + μ Σ_j s_b,j e_j
    s.t. d_{z_0} = b_0
         d_{z_{k+1}} − A_k d_{z_k} − B_k d_{u_k} + p_k − m_k = b_{k+1},   p_k, m_k ≥ 0     (y)
         lb ≤ d ≤ ub                                                                  (λ_b)
         g_jᵀ d − e_j ≤ h_j,   e_j ≥ 0                                                    (ν)

The dynamics rows, not the bounds, take the slacks: the SQP keeps every iterate inside its
(linear) bounds and measures infeasibility as θ = ‖g‖₁ + Σ s_b max(0, J_j − δ_j), which
m − p and e linearise, so d = 0 with p − m = −b is feasible (the QP always has a solution)
and the predicted θ never exceeds the current one. μ larger than the multipliers of a
feasible subproblem makes it that subproblem's solution (exact penalty); otherwise the step
reduces the linearised infeasibility, its multipliers bounded by μ. Objective bounds are
linearised here (the second-order cone of Clarabel's LO stage 2 is not made elastic).

Assembled as scipy sparse matrices on each call (a fallback, not the fast path) and solved by
the native API of the backend's QP solver: Clarabel, PIQP, or OSQP.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from solvers.sqp.qp.pattern import QPData, QPSolution, QPStructure, Timer

LOOSE = 1e-9  # a slack above this (relative to max(1, ‖b‖∞)) marks its row as relaxed
ELASTIC_KINDS = {"clarabel": "clarabel", "piqp": "piqp", "cvxpy-clarabel": "clarabel", "cvxpy-piqp": "piqp",
                 "cvxpy-osqp": "osqp"}


def _blocks(s: QPStructure, data: QPData) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    """(upper triangle of H, the dynamics rows on d) as sparse matrices."""
    H = sp.block_diag([*data.H, data.HN], format="csc")
    rows = [sp.hstack([sp.identity(s.nx), sp.csc_matrix((s.nx, s.n - s.nx))])]
    for k in range(s.N):
        blk = sp.lil_matrix((s.nx, s.n))
        blk[:, k * s.nv : k * s.nv + s.nx] = -data.A[k]
        blk[:, k * s.nv + s.nx : (k + 1) * s.nv] = -data.B[k]
        blk[:, (k + 1) * s.nv : (k + 1) * s.nv + s.nx] = np.eye(s.nx)
        rows.append(blk)
    return sp.triu(H, format="csc"), sp.vstack(rows, format="csc")


class ElasticProblem:
    """The Sℓ1QP of one subproblem in the variables x = (d, p, m, e)."""

    def __init__(self, s: QPStructure, data: QPData, mu: float, s_b: np.ndarray) -> None:
        self.s = s
        n, ns, nb = s.n, s.N * s.nx, s.n_linear
        self.ns, self.nb = ns, nb
        self.nvar = n + 2 * ns + nb
        P, Ad = _blocks(s, data)
        self.P = sp.block_diag([P, sp.csc_matrix((2 * ns + nb, 2 * ns + nb))], format="csc")
        self.c = np.concatenate([data.q, np.full(2 * ns, mu), mu * np.broadcast_to(s_b, (nb,))])
        slack = sp.vstack([sp.csc_matrix((s.nx, 2 * ns)),
                           sp.hstack([sp.identity(ns), -sp.identity(ns)])], format="csc")
        self.Aeq = sp.hstack([Ad, slack, sp.csc_matrix((s.n_eq, nb))], format="csc")
        self.beq = data.b
        if nb:
            self.G = sp.hstack([sp.csc_matrix(data.lin_g), sp.csc_matrix((nb, 2 * ns)), -sp.identity(nb)], format="csc")
            self.h = np.asarray(data.lin_h, float)
        else:
            self.G, self.h = sp.csc_matrix((0, self.nvar)), np.zeros(0)
        self.lb = np.concatenate([data.lb, np.zeros(2 * ns + nb)])
        self.ub = np.concatenate([data.ub, np.full(2 * ns + nb, np.inf)])

    def slack(self, x: np.ndarray) -> float:
        """The linearised infeasibility Σ(p + m) + Σ e at x."""
        return float(np.sum(np.maximum(x[self.s.n :], 0.0)))


def solve_elastic(kind: str, s: QPStructure, data: QPData, mu: float, s_b: np.ndarray, tol: float,
                  max_iter: int) -> tuple[QPSolution, float]:
    """(the Sℓ1QP's solution in the QP's terms: d, y, λ_b, ν; its linearised infeasibility Σ slacks)."""
    clock = Timer()
    prob = ElasticProblem(s, data, mu, s_b)
    solver = ELASTIC_KINDS[kind]
    if solver == "clarabel":
        x, y, lam, nu, status, ok, it, solver_s = _clarabel(prob, tol, max_iter)
    elif solver == "piqp":
        x, y, lam, nu, status, ok, it, solver_s = _piqp(prob, tol, max_iter)
    else:
        x, y, lam, nu, status, ok, it, solver_s = _osqp(prob, tol, max_iter)
    n, ns = s.n, prob.ns
    tiny = LOOSE * max(1.0, float(np.max(np.abs(data.b), initial=0.0)))
    loose = np.concatenate([np.zeros(s.nx, bool), (x[n : n + ns] + x[n + ns : n + 2 * ns]) > tiny])
    sol = QPSolution(f"elastic: {status}", ok, x[:n].copy(), y, lam[:n].copy(), nu, it, clock(),
                     loose_rows=loose, loose_bounds=x[n + 2 * ns :] > tiny, solver_s=solver_s)
    return sol, prob.slack(x) if ok else np.inf


def _clarabel(prob: ElasticProblem, tol: float, max_iter: int) -> tuple:
    import clarabel

    lb_i = np.nonzero(np.isfinite(prob.lb))[0]
    ub_i = np.nonzero(np.isfinite(prob.ub))[0]
    I = sp.identity(prob.nvar, format="csc")
    A = sp.vstack([prob.Aeq, I[ub_i], -I[lb_i], prob.G], format="csc")
    b = np.concatenate([prob.beq, prob.ub[ub_i], -prob.lb[lb_i], prob.h])
    m_eq, m_in = prob.Aeq.shape[0], len(ub_i) + len(lb_i) + prob.G.shape[0]
    cones = [clarabel.ZeroConeT(m_eq)] + ([clarabel.NonnegativeConeT(m_in)] if m_in else [])
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = tol
    st.tol_ktratio = max(tol, 1e-10)
    st.max_iter = max_iter
    inside = Timer()
    r = clarabel.DefaultSolver(prob.P, prob.c, A, b, cones, st).solve()
    solver_s = inside()
    x, z = np.array(r.x), np.array(r.z)
    lam = np.zeros(prob.nvar)
    o = m_eq
    lam[ub_i] += z[o : o + len(ub_i)]
    o += len(ub_i)
    lam[lb_i] -= z[o : o + len(lb_i)]
    o += len(lb_i)
    status = str(r.status)
    return x, z[:m_eq].copy(), lam, z[o : o + prob.nb].copy(), status, status in ("Solved", "AlmostSolved"), \
        int(r.iterations), solver_s


def _piqp(prob: ElasticProblem, tol: float, max_iter: int) -> tuple:
    import piqp

    solver = piqp.SparseSolver()
    st = solver.settings
    st.verbose = False
    st.eps_abs = st.eps_rel = tol
    st.eps_duality_gap_abs = st.eps_duality_gap_rel = tol
    st.max_iter = max_iter
    G = prob.G if prob.nb else None
    h_l = np.full(prob.nb, -np.inf) if prob.nb else None
    h_u = prob.h if prob.nb else None
    inside = Timer()
    solver.setup(prob.P, prob.c, prob.Aeq, prob.beq, G, h_l, h_u, prob.lb, prob.ub)
    status = solver.solve()
    solver_s = inside()
    r = solver.result
    nu = np.asarray(r.z_u) - np.asarray(r.z_l) if prob.nb else np.zeros(0)
    return (np.array(r.x), np.array(r.y), np.asarray(r.z_bu) - np.asarray(r.z_bl), nu,
            str(status).removeprefix("Status."), status == piqp.PIQP_SOLVED, int(r.info.iter), solver_s)


def _osqp(prob: ElasticProblem, tol: float, max_iter: int) -> tuple:
    import osqp

    I = sp.identity(prob.nvar, format="csc")
    A = sp.vstack([prob.Aeq, I, prob.G], format="csc")
    l = np.concatenate([prob.beq, prob.lb, np.full(prob.nb, -np.inf)])
    u = np.concatenate([prob.beq, prob.ub, prob.h])
    solver = osqp.OSQP()
    inside = Timer()
    solver.setup(prob.P, prob.c, A, l, u, verbose=False, eps_abs=tol, eps_rel=tol, max_iter=max(max_iter, 10_000),
                 polish=True)
    r = solver.solve()
    solver_s = inside()
    m_eq = prob.Aeq.shape[0]
    z = np.asarray(r.y)
    status = str(r.info.status)
    return (np.asarray(r.x), z[:m_eq].copy(), z[m_eq : m_eq + prob.nvar].copy(), z[m_eq + prob.nvar :].copy(),
            status, status in ("solved",), int(r.info.iter), solver_s)
