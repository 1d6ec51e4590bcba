"""pmp-newton at long horizons: the Marquardt-shifted Riccati step (solvers/pmp/riccati.py) and paper-ws at N = 160."""

from __future__ import annotations

import casadi as ca
import numpy as np

from bench.closed_loop import run_closed_loop
from problems.build import build_problem
from problems.scenario import load_builtin
from solvers import make_solver
from solvers.pmp.riccati import riccati_solve


def _condensed(Hzz, Hzu, Huu, A, B, Ezz) -> np.ndarray:
    """Φ's Hessian from the stage blocks by the sensitivities dz_k = S_k du (dz_0 = 0), densely."""
    N, nx, nu = Huu.shape[0], A.shape[1], Huu.shape[1]
    S = [np.zeros((nx, N * nu))]
    for k in range(N):
        S.append(A[k] @ S[k])
        S[k + 1][:, k * nu:(k + 1) * nu] += B[k]
    H = S[N].T @ Ezz @ S[N]
    for k in range(N):
        E = np.zeros((nu, N * nu))
        E[:, k * nu:(k + 1) * nu] = np.eye(nu)
        cross = S[k].T @ Hzu[k] @ E
        H += S[k].T @ Hzz[k] @ S[k] + cross + cross.T + E.T @ Huu[k] @ E
    return H


def test_shifted_riccati_step_solves_the_shifted_dense_system():
    """With shift s the recursion's step is −(∇²Φ + s·diag|diag ∇²Φ|)⁻¹ r, ∇²Φ condensed from its blocks."""
    rng = np.random.default_rng(3)
    N, nx, nu, shift = 6, 3, 2, 0.5

    def sym(n: int, lift: float) -> np.ndarray:
        M = rng.normal(size=(n, n))
        return M @ M.T + lift * np.eye(n)

    Hzz = np.array([sym(nx, 0.1) for _ in range(N)])
    Huu = np.array([sym(nu, 1.0) for _ in range(N)])
    Hzu = 0.1 * rng.normal(size=(N, nx, nu))
    A = np.eye(nx) + 0.2 * rng.normal(size=(N, nx, nx))
    B = rng.normal(size=(N, nx, nu))
    Ezz = sym(nx, 0.1)
    r = rng.normal(size=(nu, N))
    side = [ca.MX.sym(n, M.shape[1], M.shape[0] * M.shape[2]) for n, M in zip("zxuab", (Hzz, Hzu, Huu, A, B))]
    E, R = ca.MX.sym("E", nx, nx), ca.MX.sym("R", nu, N)
    D = riccati_solve(*side, E, R, N, 1, shift)[0]
    f = ca.Function("shifted", [*side, E, R], [D])
    by_stage = [np.hstack(list(M)) for M in (Hzz, Hzu, Huu, A, B)]
    d = np.array(f(*by_stage, Ezz, r)).ravel(order="F")
    H = _condensed(Hzz, Hzu, Huu, A, B, Ezz)
    dense = np.linalg.solve(H + shift * np.diag(np.abs(np.diag(H))), -r.ravel(order="F"))
    assert np.linalg.norm(d - dense) <= 1e-10 * np.linalg.norm(dense)


def test_paper_ws_at_n160_converges_in_few_iterations():
    """The exact Hessian is indefinite along most warm solves at N = 160. With Gauss-Newton there the first 7 warm
    steps took 294 iterations, the 6th ending at max_iter (100); with the shifted step 125, none failed."""
    problem = build_problem(load_builtin("paper-ws").with_(horizon=160))
    log = run_closed_loop(problem, make_solver("pmp-newton"), steps=8)
    rows = log.rows[:-1]
    assert all(row["success"] for row in rows), [row["status"] for row in rows]
    assert sum(row["iterations"] for row in rows[1:]) <= 200
