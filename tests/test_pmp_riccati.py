"""pmp-newton's structured Newton step (solvers/pmp/riccati.py) against dense references, and long horizons.

The references are independent of the recursion: Φ's Hessian by AD of H_ω (Functions.newton), the
Gauss-Newton Hessian from the stacked weighted residuals by AD, both solved densely.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from problems.ocp import Guess, Scalarization
from solvers import make_solver
from solvers.pmp import Theta
from tests.helpers import problem_for

GAMMA = 1e-4
NO_JIT = {"jit": False}


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a.ravel(order="F") - b.ravel(order="F")) / np.linalg.norm(b.ravel(order="F")))


def _dense_step(fun, U, theta, gamma):
    F, Jac, _ = fun.newton(U, theta, gamma)
    return np.linalg.solve(Jac, -F.ravel(order="F")).reshape(U.shape, order="F"), Jac


@pytest.fixture(scope="module")
def ws():
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    scal = Scalarization((0.5, 0.5))
    r = make_solver("pmp-newton", NO_JIT).solve(pb.ocp, z0, P, scal, cold)
    assert r.success, r.status
    fun = make_solver("pmp-newton", NO_JIT)._functions(pb.ocp, ())
    return pb, fun, Theta(z0, P.T, np.asarray(scal.weights), np.zeros(0)), r


def test_riccati_step_is_the_dense_newton_step_on_ws(ws):
    """Off the solution (Φ's Hessian positive definite there): the exact Newton step, to rounding."""
    pb, fun, theta, r = ws
    U = r.U.T.copy()
    U[:, :3] *= 0.9
    F, _, Z, Lam, J = fun.residual(U, theta, GAMMA)
    d, exact, _ = fun.newton_step(U, theta, GAMMA, F, Z, Lam, J)
    dense, Jac = _dense_step(fun, U, theta, GAMMA)
    assert exact and np.linalg.eigvalsh(0.5 * (Jac + Jac.T))[0] > 0
    assert _relative(d, dense) <= 1e-9  # measured 2e-14


def test_riccati_step_is_the_dense_newton_step_on_lo_stage_2():
    """J1 ≤ δ active in the AL (ρ ∇J1 ∇J1ᵀ couples all stages): the same step as the dense Hessian's."""
    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    solver = make_solver("pmp-newton", NO_JIT)
    r1 = solver.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    lo = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(r1.J[0])),))
    r2 = solver.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
    assert r1.success and r2.success, r2.status
    fun = solver._functions(pb.ocp, (0,))
    theta = Theta(z0, P.T, np.asarray(lo.weights), np.array([lo.bounds[0][1]]))
    theta.nu, theta.rho = r2.nu.copy(), 1e-2
    U = r2.U.T.copy()
    U[:, :3] *= 0.95
    F, _, Z, Lam, J = fun.residual(U, theta, GAMMA)
    assert theta.nu[0] + theta.rho * (J[0, 0] - theta.delta[0]) > 0  # the rank-one term is in the Hessian
    d, exact, _ = fun.newton_step(U, theta, GAMMA, F, Z, Lam, J)
    dense, _ = _dense_step(fun, U, theta, GAMMA)
    assert exact
    assert _relative(d, dense) <= 1e-9


def _gauss_newton_hessian(pb, theta, U, gamma, fun):
    """2 Σ_i c_i ∂ρ_iᵀ diag(W_i) ∂ρ_i over the single-shooting residuals ρ_i(U), plus the barrier's curvature."""
    ocp = pb.ocp
    u = ca.SX.sym("U", ocp.nu, ocp.N)
    z = [ca.DM(theta.x0)]
    for k in range(ocp.N):
        z.append(ocp.dynamics(z[-1], u[:, k]))
    H = 0
    for c, ob in zip(theta.c, ocp.objectives):
        rows = [ca.sqrt(ca.DM(ob.stage_weight[k])) * ob.stage_residual(z[k], u[:, k], theta.P[:, k])
                for k in range(ocp.N)]
        rows.append(ca.sqrt(ca.DM(ob.terminal_weight)) * ob.terminal_residual(z[ocp.N], theta.P[:, ocp.N]))
        Jr = ca.Function("Jr", [u], [ca.jacobian(ca.vertcat(*rows), ca.vec(u))])(U)
        H = H + 2 * c * np.asarray(Jr.T @ Jr)
    return H + np.diag(fun.barrier_derivatives(U, gamma)[1].ravel(order="F"))


def test_gauss_newton_step_where_the_hessian_is_indefinite(ws):
    """At the cold guess Φ's Hessian is indefinite: the step solves the Gauss-Newton system, a descent direction."""
    pb, fun, theta, _ = ws
    U = fun.push_inside(pb.start()[2].U.T)
    F, _, Z, Lam, J = fun.residual(U, theta, 1.0)
    _, Jac = _dense_step(fun, U, theta, 1.0)
    assert np.linalg.eigvalsh(0.5 * (Jac + Jac.T))[0] < 0
    d, exact, _ = fun.newton_step(U, theta, 1.0, F, Z, Lam, J)
    assert not exact
    H = _gauss_newton_hessian(pb, theta, U, 1.0, fun)
    reference = np.linalg.solve(H, -F.ravel(order="F")).reshape(U.shape, order="F")
    assert _relative(d, reference) <= 1e-8
    assert float(np.sum(F * d)) < 0


def test_feedback_trial_leaves_along_the_newton_step(ws):
    """U(α) of the line search: U at α = 0, tangent d (the feedback only corrects the states' second order)."""
    pb, fun, theta, r = ws
    U = r.U.T.copy()
    U[:, :3] *= 0.9
    F, _, Z, Lam, J = fun.residual(U, theta, GAMMA)
    d, _, feedback = fun.newton_step(U, theta, GAMMA, F, Z, Lam, J)
    np.testing.assert_allclose(fun.trial(U, theta, feedback, 0.0), U, rtol=0, atol=1e-12)
    errors = [_relative((fun.trial(U, theta, feedback, a) - U) / a, d) for a in (1e-3, 1e-4)]
    assert errors[1] <= 1e-3 and errors[1] < errors[0] / 5, errors  # O(α)
    assert np.max(np.abs(fun.trial(U, theta, feedback, 1.0) - (U + d))) > 0  # the states' deviation fed back


def test_model_curvature_is_the_dense_diagonal(ws):
    """C/GMRES's preconditioner: diag ∇²Φ less the barrier's curvature, by the O(N) recursion."""
    pb, fun, theta, r = ws
    U = r.U.T.copy()
    _, Jac = _dense_step(fun, U, theta, GAMMA)
    dense = np.diag(Jac) - fun.barrier_derivatives(U, GAMMA)[1].ravel(order="F")
    D = fun.model_curvature(U, theta, GAMMA).ravel(order="F")
    assert np.max(np.abs(D - dense)) <= 1e-9 * np.max(np.abs(dense))


@pytest.mark.parametrize("name", ["paper-ws", "authors-ws"])
def test_cold_solve_at_a_long_horizon_matches_ipopt(name):
    """Cold WS and LO stage-1 solves at N = 80: along U + αd they ended in a failed line search.

    (paper-lo, and N = 40, behave alike when measured; left out to keep this file short.)
    """
    pb = problem_for(name, horizon=80)
    z0, P, cold = pb.start()
    a = pb.logistic_alpha(pb.initial_xi())
    ipopt, pmp = make_solver("ipopt", {"tol": 1e-10}), make_solver("pmp-newton", NO_JIT)
    for scal in (Scalarization((a, 1 - a)), Scalarization((1.0, 0.0))):
        ref = ipopt.solve(pb.ocp, z0, P, scal, cold)
        r = pmp.solve(pb.ocp, z0, P, scal, cold)
        assert ref.success and r.success, r.status
        assert abs(r.objective - ref.objective) <= 1e-6 * ref.objective, (r.objective, ref.objective)
