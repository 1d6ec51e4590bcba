"""The PMP backends: the same solution as the barrier NLP by IPOPT, the barrier bias, closed loop, LO, failures."""

import casadi as ca
import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from problems.errors import ScenarioError
from problems.ocp import Guess, Scalarization
from solvers import make_solver
from solvers.pmp import Theta
from solvers.pmp.cgmres import continuation
from tests.helpers import problem_for

TIGHT = {"tol": 1e-10}


def _barrier_nlp(ocp, z0, P, weights, gamma, U0):
    """min Σ c_i J_i − γ Σ_k Σ_j (log(u − lb) + log(ub − u)) s.t. the dynamics, by IPOPT without bounds.

    Multiple shooting, rows g = (z_0 − x̂, z_{k+1} − h(z_k, u_k)): its multipliers are lam_dyn.
    """
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    Z, U = ca.SX.sym("Z", nx, N + 1), ca.SX.sym("U", nu, N)
    J = ocp.objective_expressions(Z, U, ca.DM(P.T))
    f = sum(c * Ji for c, Ji in zip(weights, J))
    for k in range(N):
        for j in range(nu):
            f -= gamma * (ca.log(U[j, k] - ocp.lbu[j]) + ca.log(ocp.ubu[j] - U[j, k]))
    g = [Z[:, 0] - z0] + [Z[:, k + 1] - ocp.dynamics(Z[:, k], U[:, k]) for k in range(N)]
    opts = {"print_time": False, "show_eval_warnings": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
            "ipopt.tol": 1e-12, "ipopt.max_iter": 3000}
    solver = ca.nlpsol("barrier", "ipopt", {"x": ca.vertcat(ca.vec(Z), ca.vec(U)), "f": f, "g": ca.vertcat(*g)}, opts)
    sol = solver(x0=np.concatenate([ocp.rollout(z0, U0).ravel(), U0.ravel()]), lbg=0, ubg=0)
    w = np.asarray(sol["x"]).ravel()
    return w[nx * (N + 1):].reshape(N, nu), np.asarray(sol["lam_g"]).reshape(N + 1, nx), solver.stats()


@pytest.fixture(scope="module")
def ws():
    pb = problem_for("paper-ws")
    xi = pb.initial_xi()
    z0, P, cold = pb.start(xi)
    a = pb.logistic_alpha(xi)
    scal = Scalarization((a, 1 - a))
    exact = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, scal, cold)
    assert exact.success
    return pb, z0, P, cold, scal, exact


def test_newton_solves_the_barrier_nlp(ws):
    """PMP (17) and IPOPT on the barrier-augmented NLP: the same problem, two methods."""
    pb, z0, P, cold, scal, exact = ws
    ocp = pb.ocp
    r = make_solver("pmp-newton").solve(ocp, z0, P, scal, cold)
    assert r.success, r.status
    # IPOPT starts from the exactly constrained solution moved inside the box: independent of PMP.
    width = ocp.ubu - ocp.lbu
    U0 = np.clip(exact.U, ocp.lbu + 1e-3 * width, ocp.ubu - 1e-3 * width)
    U_b, lam_b, stats = _barrier_nlp(ocp, z0, P, scal.weights, 1e-4, U0)
    assert stats["success"] or stats["return_status"] == "Search_Direction_Becomes_Too_Small", stats["return_status"]
    assert np.max(np.abs(r.U - U_b)) <= 1e-6 * np.max(np.abs(U_b))  # measured 3.5e-13
    # Costates are the NLP's dynamics multipliers (lam_dyn = −λ, IPOPT's sign).
    assert np.max(np.abs(r.lam_dyn - lam_b)) <= 1e-6 * np.max(np.abs(lam_b))
    np.testing.assert_allclose(r.Z, ocp.rollout(z0, r.U), atol=1e-9)
    np.testing.assert_array_equal(r.Z[0], z0)
    # Strictly inside, with the barrier-implied bound multipliers close to IPOPT's exact ones.
    assert np.all(r.U > ocp.lbu) and np.all(r.U < ocp.ubu)
    assert np.max(np.abs(r.lam_u - exact.lam_u)) <= 1e-2 * np.max(np.abs(exact.lam_u))
    # ‖H_ω‖∞ is reported; at an active bound its curvature γ/gap² is ~1e10, so it says little about U.
    assert np.isfinite(r.stats["stationarity"]) and r.stats["gamma"] == 1e-4


def test_gap_to_the_constrained_solution_falls_with_gamma(ws):
    """The barrier bias is O(γ): measured 1.36e-1, 1.38e-2, 1.38e-3, 1.38e-4 for γ = 1e-2 … 1e-5."""
    pb, z0, P, cold, scal, exact = ws
    gaps = []
    for gamma in (1e-2, 1e-3, 1e-4, 1e-5):
        r = make_solver("pmp-newton", {"gamma": gamma}).solve(pb.ocp, z0, P, scal, cold)
        assert r.success, (gamma, r.status)
        gaps.append(float(np.max(np.abs(r.U - exact.U))))
    assert all(b < a / 5 for a, b in zip(gaps, gaps[1:])), gaps


def test_newton_and_cgmres_closed_loops_follow_the_path():
    pb = problem_for("paper-ws")
    logs = {name: run_closed_loop(pb, make_solver(name)) for name in ("pmp-newton", "pmp-cgmres")}
    lb, ub = pb.ocp.lbu, pb.ocp.ubu
    for name, log in logs.items():
        s = log.metrics()
        assert s["steps"] == 200 and s["failed_steps"] == 0, name
        assert s["final_path_error"] < 0.01 and s["rms_path_error_second_half"] < 0.01, (name, s)
        U = np.array([[r[k] for k in ("Fu", "Fv", "Fr", "vs")] for r in log.rows[:-1]])
        assert np.all(U > lb) and np.all(U < ub), name  # strictly inside the input bounds
    cg = logs["pmp-cgmres"].rows
    assert cg[0]["status"] == "converged"  # the first call runs Newton to convergence
    assert all(r["status"] == "continuation step" for r in cg[1:-1])
    assert all(r["stat_gmres_iterations"] >= 1 for r in cg[1:-1])
    states = ("x", "y", "psi", "u", "v", "r", "s")
    traj = {name: np.array([[r[k] for k in states] for r in log.rows]) for name, log in logs.items()}
    distance = np.max(np.abs(traj["pmp-cgmres"] - traj["pmp-newton"]))
    # Measured 3.16e-2 (max over states and steps), the same for every Krylov dimension ≥ 15 and
    # for exact linear solves: the gap is that of one continuation update per step, not GMRES's.
    assert distance < 0.05, distance


def test_cgmres_update_with_a_full_krylov_space_is_the_newton_step(ws):
    """With krylov_dim = N·nu and ζΔt = 1 the update is Newton's step (forward differences aside)."""
    pb, z0, P, cold, scal, exact = ws
    ocp = pb.ocp
    newton = make_solver("pmp-newton").solve(ocp, z0, P, scal, cold)
    solver = make_solver("pmp-cgmres", {"krylov_dim": ocp.N * ocp.nu, "jit": False})
    fun = solver._functions(ocp, ())
    theta = Theta(z0, P.T, np.asarray(scal.weights), np.zeros(0))
    U = newton.U.T.copy()
    U[:3] *= 0.9  # off the solution, inside the bounds
    F, Jac, _ = fun.newton(U, theta, 1e-4)
    update = continuation(ocp, ocp.N * ocp.nu, False)(U, z0, P.T, theta.c, np.zeros(U.size), np.ones(U.size),
                                                         1e-4, 1.0, 1e-6)
    U_new = update.U
    lo, hi = (g.ravel(order="F") for g in fun.gaps(U))
    step = np.clip(np.linalg.solve(Jac, -F.ravel(order="F")), -0.995 * lo, 0.995 * hi)
    du = (U_new - U).ravel(order="F")
    assert np.max(np.abs(du - step)) <= 1e-4 * np.max(np.abs(step))  # measured 3.3e-6


def test_lo_multiplier_agrees_with_ipopt_up_to_the_barrier_bias():
    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    ipopt, pmp = make_solver("ipopt", TIGHT), make_solver("pmp-newton")
    stage1 = Scalarization((1.0, 0.0))
    r1 = ipopt.solve(pb.ocp, z0, P, stage1, cold)
    p1 = pmp.solve(pb.ocp, z0, P, stage1, cold)
    assert r1.success and p1.success, p1.status
    assert abs(p1.J[0] - r1.J[0]) <= 1e-6 * r1.J[0]
    lo = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(r1.J[0])),))
    r2 = ipopt.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
    p2 = pmp.solve(pb.ocp, z0, P, lo, Guess(p1.Z, p1.U))
    assert r2.success and p2.success, p2.status
    assert r2.nu[0] > 0 and p2.nu[0] > 0  # the bound J1 ≤ δ is active
    assert abs(p2.J[0] - lo.bounds[0][1]) <= 1e-8 * lo.bounds[0][1]
    assert abs(p2.nu[0] - r2.nu[0]) <= 1e-5 * r2.nu[0]  # measured 3.4e-7 at γ = 1e-4


@pytest.mark.parametrize("options,key", [
    ({"gama": 1.0}, "solver.gama"), ({"gamma": -1.0}, "solver.gamma"), ({"krylov_dim": -1}, "solver.krylov_dim"),
    ({"zeta_dt": 2.0}, "solver.zeta_dt"), ({"jit": "yes"}, "solver.jit"), ({"fd_step": "small"}, "solver.fd_step"),
])
def test_bad_options_name_the_key(options, key):
    with pytest.raises(ScenarioError) as err:
        make_solver("pmp-cgmres", options)
    assert err.value.field == key


@pytest.mark.parametrize("name", ["pmp-newton", "pmp-cgmres"])
def test_nan_state_is_a_failure_status(name):
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    z0 = z0.copy()
    z0[1] = np.nan
    r = make_solver(name).solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    assert not r.success and r.status


def test_state_bounds_are_barriers():
    """ṡ's bounds of the path dynamics (39): log-barriers on the states (tests/test_pmp_state_bounds.py)."""
    from dataclasses import replace

    pb = problem_for("paper-ws")
    pb = problem_for("paper-ws", conventions=replace(pb.scenario.conventions, path_dynamics="second-order"))
    z0, P, cold = pb.start()
    scal = Scalarization((0.5, 0.5))
    r = make_solver("pmp-newton").solve(pb.ocp, z0, P, scal, cold)
    ref = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, scal, cold)
    assert r.success and ref.success, r.status
    assert abs(r.objective - ref.objective) <= 1e-3 * max(1.0, abs(ref.objective))


def test_cached_sweeps_let_the_problem_go():
    """The per-OCP caches (sweeps, C/GMRES memory) hold nothing that refers to the OCP."""
    import gc
    import weakref

    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    solver = make_solver("pmp-cgmres", {"jit": False})
    first = solver.solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    assert first.success and solver.solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), first.as_guess()).success
    ref = weakref.ref(pb.ocp)
    del pb
    gc.collect()
    assert ref() is None
