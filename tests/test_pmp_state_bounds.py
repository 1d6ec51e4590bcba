"""State bounds in the PMP backends: log-barriers on ṡ's bounds, the augmented Lagrangian on ξ̃_N = 0 (27).

The terminal scenarios of Section V against IPOPT (tol 1e-10): cold solves from a start on the bound
ṡ = 0 (the relaxed barrier's start), the sweeps' gradient and the Riccati step against CasADi's AD with
the state terms in Φ, the C/GMRES update with a full Krylov space, the line search's rejection of a
rollout outside the bounds, and short closed loops.
"""

import numpy as np
import pytest

from bench.closed_loop import STATE_COLUMNS, run_closed_loop
from bench.theorems import theorem2_check
from problems.ocp import Guess, Scalarization
from solvers import backend, make_solver
from solvers.pmp import Theta
from solvers.pmp.cgmres import continuation
from tests.helpers import problem_for

TIGHT = {"tol": 1e-10}


@pytest.fixture(scope="module")
def ws():
    pb = problem_for("paper-ws-terminal")
    xi = pb.initial_xi()
    z0, P, cold = pb.start(xi)
    a = pb.logistic_alpha(xi)
    scal = Scalarization((a, 1 - a))
    ref = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, scal, cold)
    r = make_solver("pmp-newton").solve(pb.ocp, z0, P, scal, cold)
    assert ref.success and r.success, r.status
    return pb, z0, P, cold, scal, ref, r


def test_records_take_state_bounds():
    assert backend("pmp-newton").capabilities.state_bounds and backend("pmp-cgmres").capabilities.state_bounds


def test_cold_ws_solve_with_the_terminal_set_matches_ipopt(ws):
    pb, z0, P, cold, scal, ref, r = ws
    # The nominal start has ṡ = 0 on its bound ṡ ≥ 0 along the horizon: not strictly inside.
    assert np.min(cold.Z[1:, 7]) <= 0.0
    assert abs(r.objective - ref.objective) <= 1e-6 * ref.objective  # measured 3.5e-8 (the barrier's bias)
    assert np.max(np.abs(r.U - ref.U)) <= 0.1  # measured 1.1e-2 on inputs of size 500
    assert np.max(np.abs(r.Z[-1, :6])) <= 1e-9  # ξ̃_N = 0 to the AL's tolerance
    assert np.all(r.Z[1:, 7] > 0) and np.all(r.Z[1:, 7] < 2)
    # The multipliers of ξ̃_N = 0 in IPOPT's sign (measured 8e-6 relative), the costates as IPOPT's lam_dyn.
    lam_ref = ref.lam_z[-1, :6]
    assert np.max(np.abs(r.lam_z[-1, :6] - lam_ref)) <= 1e-4 * np.max(np.abs(lam_ref))
    assert np.max(np.abs(r.lam_dyn - ref.lam_dyn)) <= 1e-4 * np.max(np.abs(ref.lam_dyn))
    assert np.all(r.lam_z[1:, 7] < 0)  # barrier-implied, > 0 near the upper bound only: ṡ is nearer 0


def test_active_state_bound_and_its_multipliers_match_ipopt():
    """authors-lo-section5's stage 1: ṡ ≥ 0 active on four stages (IPOPT's multipliers −6e2 … −2e3)."""
    pb = problem_for("authors-lo-section5")
    z0, P, cold = pb.start()
    scal = Scalarization((1.0, 0.0))
    ref = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, scal, cold)
    r = make_solver("pmp-newton").solve(pb.ocp, z0, P, scal, cold)
    assert ref.success and r.success, r.status
    assert abs(r.objective - ref.objective) <= 1e-6 * ref.objective  # measured 3.9e-8
    active = ref.lam_z[:, 7] < -1.0
    assert active.sum() >= 3 and np.all(r.Z[active, 7] < 1e-5) and np.all(r.Z[1:, 7] > 0)
    assert np.max(np.abs(r.lam_z[active, 7] - ref.lam_z[active, 7])) <= 0.05 * np.max(np.abs(ref.lam_z[active, 7]))


def _inside_point(pb, r):
    """The solution with its inputs moved off it, 1 % of their range inside their bounds (ṡ stays in (0, 2))."""
    ocp = pb.ocp
    width = (ocp.ubu - ocp.lbu)[:, None]
    U = np.clip(r.U.T, ocp.lbu[:, None] + 1e-2 * width, ocp.ubu[:, None] - 1e-2 * width)
    U[3] *= 0.8
    U[2] *= 0.9
    return U


def test_sweeps_and_riccati_step_include_the_state_terms(ws):
    """H_ω is ∇Φ with the state barrier and the AL in it (central differences); the stage blocks' curvature is AD's."""
    pb, z0, P, cold, scal, ref, r = ws
    solver = make_solver("pmp-newton", {"jit": False})
    fun = solver._functions(pb.ocp, ())
    theta = Theta(z0, P.T, np.asarray(scal.weights), np.zeros(0))
    theta.mu = np.random.default_rng(1).normal(0, 1e3, theta.mu.shape) * fun.states.eq.T
    theta.rho_x = 1e3
    U = _inside_point(pb, r)
    gamma = 1e-2
    F, Phi, Z, Lam, J = fun.residual(U, theta, gamma)
    assert fun.inside(U, Z)
    V = np.random.default_rng(2).normal(size=U.shape)
    h = 1e-6
    dPhi = (fun.residual(U + h * V, theta, gamma)[1] - fun.residual(U - h * V, theta, gamma)[1]) / (2 * h)
    assert abs(dPhi - np.sum(F * V)) <= 1e-5 * np.sum(np.abs(F * V))
    _, Jac, _ = fun.newton(U, theta, gamma)
    # The stage blocks' diagonal (the C/GMRES preconditioner's model curvature) is the dense Hessian's less Γ.
    D = fun.model_curvature(U, theta, gamma).ravel(order="F")
    Gamma = fun.barrier_derivatives(U, gamma)[1].ravel(order="F")
    assert np.max(np.abs(D + Gamma - np.diag(Jac))) <= 1e-8 * np.max(np.abs(np.diag(Jac)))


def test_cgmres_update_with_a_full_krylov_space_is_the_newton_step_with_state_terms(ws):
    pb, z0, P, cold, scal, ref, r = ws
    ocp = pb.ocp
    fun = make_solver("pmp-newton", {"jit": False})._functions(ocp, ())
    theta = Theta(z0, P.T, np.asarray(scal.weights), np.zeros(0))
    theta.mu = -r.lam_z[1:].T * fun.states.eq.T * 0.9
    theta.rho_x = 1e3
    U = _inside_point(pb, r)
    F, Jac, _ = fun.newton(U, theta, 1e-4)
    update = continuation(ocp, ocp.N * ocp.nu, False)(U, z0, P.T, theta.c, np.zeros(U.size), np.ones(U.size),
                                                         1e-4, 1.0, 1e-6, theta.mu, theta.rho_x)
    lo, hi = (g.ravel(order="F") for g in fun.gaps(U))
    step = np.clip(np.linalg.solve(Jac, -F.ravel(order="F")), -0.995 * lo, 0.995 * hi)
    du = (update.U - U).ravel(order="F")
    assert np.max(np.abs(du - step)) <= 1e-3 * np.max(np.abs(step))
    F_at, Phi_at = fun.residual(update.U, theta, 1e-4)[:2]  # the update's outputs are the sweeps' at u⁺
    assert np.max(np.abs(update.F - F_at)) <= 1e-9 * max(1.0, np.max(np.abs(F_at)))
    assert abs(update.Phi - Phi_at) <= 1e-12 * abs(Phi_at)


def test_line_search_rejects_a_rollout_outside_and_the_relaxed_barrier_is_finite(ws):
    pb, z0, P, cold, scal, ref, r = ws
    fun = make_solver("pmp-newton")._functions(pb.ocp, ())
    theta = Theta(z0, P.T, np.asarray(scal.weights), np.zeros(0))
    U = r.U.T.copy()
    U[3] = -1.0  # s̈ < 0 from ṡ_0 = 0: ṡ < 0 on z_1 … z_N, inputs inside their bounds
    assert fun.strictly_inside(U) and not fun.states.inside(fun.residual(U, theta, 1e-4)[2])
    assert np.isnan(fun.merit(U, theta, 1e-4)[1])
    theta.relax = 1e-2
    F, Phi = fun.merit(U, theta, 1e-4)[:2]
    assert np.isfinite(Phi) and np.all(np.isfinite(F))


@pytest.fixture(scope="module")
def loops():
    pb = problem_for("paper-ws-terminal")
    return pb, {name: run_closed_loop(pb, make_solver(name), steps=12) for name in ("ipopt", "pmp-newton", "pmp-cgmres")}


@pytest.mark.parametrize("name,bound", [("pmp-newton", 1e-3), ("pmp-cgmres", 0.5)])
def test_short_closed_loop_follows_ipopt(loops, name, bound):
    pb, logs = loops
    log = logs[name]
    assert log.status == "completed" and all(r["success"] for r in log.rows[:-1]), log.status_counts()
    X = np.array([[row[c] for c in STATE_COLUMNS] for row in log.rows])
    X0 = np.array([[row[c] for c in STATE_COLUMNS] for row in logs["ipopt"].rows])
    assert np.max(np.abs(X - X0)) <= bound  # 100 steps measured: pmp-newton 1.5e-4, pmp-cgmres 0.29
    rep = theorem2_check(log)
    assert rep["failed_steps"] == 0 and rep["error_final"] < rep["error_initial"]


def test_terminal_set_is_solved_by_the_kkt_step_not_by_outer_iterations(loops):
    """The equalities ξ̃_N = 0 by Newton on the KKT system in (U, μ) (Functions.kkt_step): a warm step needs a few
    iterations. With μ fixed per inner solve (μ ← μ + ρ_x g outside), each outer iteration cut ‖g‖ by ~4 only, and
    steps 1 … 11 took 1113 Newton iterations in all (82 … 189 each; measured 344 with the KKT step)."""
    pb, logs = loops
    iterations = [row["iterations"] for row in logs["pmp-newton"].rows[1:12]]
    assert sum(iterations) <= 600 and max(iterations[3:]) <= 60, iterations


def test_terminal_inequality_is_refused():
    pb = problem_for("paper-lo-terminal", terminal="lqr")
    z0, P, cold = pb.start()
    r = make_solver("pmp-newton").solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    assert not r.success and r.status == "unsupported: terminal inequality"


def test_lo_stage_2_with_the_terminal_set_does_not_fall_back_to_the_stage_1_plan():
    """paper-lo-terminal's stage 2 (J1 ≤ J1* + ε beside ξ̃_N = 0): the active bound is a row of the KKT step with the
    terminal set (Functions.kkt_step), ν moves with μ. With μ fixed per inner solve and ν by ν ← ν + ρ(J1 − δ) alone,
    stage 2 failed on 42 of 100 steps (here steps 1 and 26 …: ε ~ 1e-5 takes ν ~ 1e6 … 1e7, which ρ up to 1e13 did not
    reach, and ρ_x grew to 1e14), and the stage-1 plan was applied instead; measured none of 100 with the KKT rows.
    The regime starts at step 24 where stage 1 fails on steps 3 … 7 (each failure restarts Theorem 3's ε from the
    fixed rule), at step 31 where none does (ν 9e4, then 8e5 at step 32)."""
    pb = problem_for("paper-lo-terminal")
    log = run_closed_loop(pb, make_solver("pmp-newton"), steps=36)
    fallbacks = [(k, r["status"]) for k, r in enumerate(log.rows[:-1]) if str(r["status"]).startswith("stage 2:")]
    assert not fallbacks, fallbacks
    nu = [r["nu"] for r in log.rows[:-1] if r["success"] and r.get("nu") is not None]
    assert max(nu) > 1e5  # the degenerate regime was reached (IPOPT's ν there: 1e5 … 1e7)


def test_far_warm_starts_beside_the_terminal_set_are_solved():
    """paper-lo-terminal's first steps: the stage-1 warm start (the previous plan shifted, its last input repeated)
    ends 0.7 … 1.1 off ξ̃_N = 0. There the KKT step asked for forces of 2e3 … 2e4 against bounds of 500, the
    fraction-to-boundary rule cut it to 1e-3 … 1e-1, and stage 1 failed on steps 3, 4, 5 and 7 at the iteration limit
    (100). Step 3 is solved along the projected search path (solvers.pmp.newton._backtrack) in 35 iterations; a warm
    start Newton at γ does not solve is solved again along the barrier homotopy (solvers.pmp.augmented)."""
    pb = problem_for("paper-lo-terminal")
    solver = make_solver("pmp-newton")
    stage1 = []
    solve = solver.solve

    def recording(ocp, x0, P, scal, guess):
        r = solve(ocp, x0, P, scal, guess)
        if not scal.bounds:
            stage1.append(r)
        return r

    solver.solve = recording
    log = run_closed_loop(pb, solver, steps=8)
    assert all(r["success"] for r in log.rows[:-1]), log.status_counts()
    assert stage1[3].success and stage1[3].iterations <= 60, (stage1[3].status, stage1[3].iterations)


def test_cgmres_restarts_beside_the_terminal_set_take_the_kkt_steps():
    """paper-lo-terminal by C/GMRES: after a drift, its corrections and restarts are Newton from a warm start with the
    KKT steps in (U, μ) and the projected search path (solvers/pmp/solver.py). With μ fixed per inner solve, stage 1
    failed on steps 1, 3, 6 and 9 of the first 12 (6 of 100); with the KKT steps on 1 and 4 (2 of 100)."""
    log = run_closed_loop(problem_for("paper-lo-terminal"), make_solver("pmp-cgmres"), steps=12)
    failed = [k for k, r in enumerate(log.rows[:-1]) if not r["success"]]
    assert len(failed) <= 2, [(k, log.rows[k]["status"]) for k in failed]


def test_cgmres_stage_1_updates_are_not_wrong_successes():
    """authors-lo-section5's stage 1 by C/GMRES: an update is held to the drift bound in ρ_x ‖g‖∞ too, the step
    μ ← μ + ρ_x g it implies (solvers/pmp/solver.py). With ‖H_ω‖∞ alone, updates with the terminal state still off
    the set passed the check (‖H_ω‖∞ 96 … 448 against the bound 450, ρ_x ‖g‖∞ 1.2e3 … 4.8e4) and were reported
    as successes with J1 3.0 and 227 where IPOPT from them finds 0.40 and 0.24 (2 of the first 25 steps' successes),
    and the corrupted μ failed later steps. Each stage-1 success here is checked against IPOPT from it."""
    pb = problem_for("authors-lo-section5")
    solver, ipopt = make_solver("pmp-cgmres"), make_solver("ipopt")
    stage1 = []
    solve = solver.solve

    def recording(ocp, x0, P, scal, guess):
        r = solve(ocp, x0, P, scal, guess)
        if not scal.bounds:
            stage1.append((np.array(x0), np.array(P), scal, r))
        return r

    solver.solve = recording
    run_closed_loop(pb, solver, steps=25)
    wrong = []
    for k, (x0, P, scal, r) in enumerate(stage1):
        if r.success:
            ref = ipopt.solve(pb.ocp, x0, P, scal, Guess(r.Z, r.U))
            if ref.success and r.J[0] > 2.0 * ref.J[0] + 1e-3:
                wrong.append((k, float(r.J[0]), float(ref.J[0]), r.status))
    assert sum(r.success for *_, r in stage1) >= 18 and not wrong, wrong
