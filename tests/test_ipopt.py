"""The IPOPT backend: KKT conditions computed from the problem, closed loop, Theorem 1, failures."""

from dataclasses import replace

import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from bench.kkt import kkt_report
from bench.theorem1 import theorem1_case
from problems.build import build_problem
from problems.ocp import Guess, Scalarization
from solvers import make_solver
from tests.helpers import problem_for

TIGHT = {"tol": 1e-10}
SCENARIOS = ["paper-ws", "paper-lo", "authors-ws", "authors-lo", "circle-ws", "line-lo", "figure8-ws", "waypoints-ws"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_solutions_satisfy_kkt_computed_from_the_problem(name):
    pb = problem_for(name)
    z0, P, cold = pb.start()
    solver = make_solver("ipopt", TIGHT)
    a = pb.logistic_alpha(z0[:7])
    ws = Scalarization((a, 1 - a))
    r = solver.solve(pb.ocp, z0, P, ws, cold)
    assert r.success, r.status
    assert kkt_report(pb.ocp, z0, P, ws, r.U).worst <= 1e-6
    np.testing.assert_array_equal(r.Z[0], z0)
    np.testing.assert_allclose(r.Z, pb.ocp.rollout(z0, r.U), atol=1e-8)

    r1 = solver.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    assert r1.success and kkt_report(pb.ocp, z0, P, Scalarization((1.0, 0.0)), r1.U).worst <= 1e-6
    lo = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(r1.J[0])),))
    r2 = solver.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
    assert r2.success
    report = kkt_report(pb.ocp, z0, P, lo, r2.U, r2.nu)
    assert report.worst <= 1e-6, report
    # ν estimated from the problem alone agrees with IPOPT's.
    estimate = kkt_report(pb.ocp, z0, P, lo, r2.U)
    assert estimate.worst <= 1e-6
    np.testing.assert_allclose(estimate.nu, r2.nu, rtol=1e-5, atol=1e-9)


def _second_order(name):
    pb = problem_for(name)
    conv = replace(pb.scenario.conventions, path_dynamics="second-order")
    return problem_for(name, conventions=conv)


@pytest.mark.parametrize("name", ["paper-ws", "paper-lo", "authors-ws"])
def test_second_order_path_dynamics_kkt_and_state_bound(name):
    """(39): ṡ is a state bounded by [vs_min, vs_max], s̈ the input."""
    pb = _second_order(name)
    z0, P, cold = pb.start()
    assert pb.ocp.nx == 8 and z0[7] == 0.0
    solver = make_solver("ipopt", TIGHT)
    for scal in (Scalarization((0.6, 0.4)), Scalarization((1.0, 0.0))):
        r = solver.solve(pb.ocp, z0, P, scal, cold)
        assert r.success
        np.testing.assert_allclose(np.diff(r.Z[:, 7]), pb.scenario.dt * r.U[:, 3], atol=1e-9)
        assert np.all(r.Z[:, 7] >= pb.scenario.conventions.vs_min)
        assert kkt_report(pb.ocp, z0, P, scal, r.U).worst <= 1e-6


def test_second_order_state_bound_is_checked_by_the_kkt_residual():
    """With ṡ held at its bound, dropping the state-bound multipliers would leave a residual."""
    pb = _second_order("paper-ws")
    pb = build_problem(pb.scenario.with_(conventions=replace(pb.scenario.conventions, vs_max=0.3)))
    z0, P, cold = pb.start()
    scal = Scalarization((0.6, 0.4))
    r = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, scal, cold)
    assert r.success and np.isclose(r.Z[1:, 7], 0.3, atol=1e-7).any()
    assert kkt_report(pb.ocp, z0, P, scal, r.U).worst <= 1e-6
    assert kkt_report(pb.ocp, z0, P, scal, r.U, active_tol=0.0).worst > 1e-4


def test_kkt_check_rejects_a_point_that_leaves_the_objective_bound_slack():
    """The LO optimum for a slightly smaller δ is no KKT point for δ: J1 is slack there, so ν = 0."""
    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    solver = make_solver("ipopt", TIGHT)
    r1 = solver.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    delta = pb.scenario.lo_delta(r1.J[0])
    r = solver.solve(pb.ocp, z0, P, Scalarization((0.0, 1.0), ((0, delta - 0.02),)), Guess(r1.Z, r1.U))
    assert r.success
    lo = Scalarization((0.0, 1.0), ((0, delta),))
    assert kkt_report(pb.ocp, z0, P, lo, r.U).worst > 1e-6
    assert kkt_report(pb.ocp, z0, P, lo, r.U, r.nu).worst > 1e-6


def test_kkt_check_can_fail():
    """The residual is not trivially small: a perturbed solution fails it."""
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    ws = Scalarization((0.7, 0.3))
    r = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    U = r.U.copy()
    U[3, 2] = np.clip(U[3, 2] + 1.0, -500, 500)
    assert kkt_report(pb.ocp, z0, P, ws, U).worst > 1e-4
    assert kkt_report(pb.ocp, z0, P, Scalarization((0.3, 0.7)), r.U).worst > 1e-4


def test_closed_loop_paper_ws_converges_within_bounds():
    pb = problem_for("paper-ws")
    log = run_closed_loop(pb, make_solver("ipopt"))
    s = log.metrics()
    assert s["steps"] == 200 and s["failed_steps"] == 0
    assert s["final_path_error"] < 0.01
    assert s["rms_path_error_second_half"] < 0.01
    assert s["max_abs_force"] <= 500.0
    assert s["min_vs"] >= 0.0
    assert log.rows[-1]["s"] > 10.0  # forward motion along the path


@pytest.mark.parametrize("name,epsilon", [("paper-lo", 1000.0), ("authors-lo", 1000.0), ("paper-ws", 10.0)])
def test_theorem1_active_case(name, epsilon):
    case = theorem1_case(problem_for(name), make_solver("ipopt", TIGHT), epsilon)
    assert case["lo_success"] and case["active"] and case["nu"] > 0
    assert case["alpha"] == pytest.approx(case["nu"] / (1 + case["nu"]))
    assert case["kkt_ws_at_lo"] <= 1e-6
    assert case["warm"]["success"] and case["warm"]["rel_dU"] <= 1e-8
    cold = case["cold"]
    assert cold["success"]
    if not cold["same_point"]:  # another local minimum of the nonconvex WS problem: no LO point
        assert cold["violates_J1_bound"], cold


def test_theorem1_inactive_case():
    case = theorem1_case(problem_for("paper-lo"), make_solver("ipopt", TIGHT), 1e5)
    assert case["lo_success"] and not case["active"]
    assert case["nu"] == pytest.approx(0.0, abs=1e-8) and case["alpha"] == pytest.approx(0.0, abs=1e-8)
    assert case["J1"] < case["delta"]
    assert case["kkt_ws_at_lo"] <= 1e-6 and case["warm"]["rel_dU"] <= 1e-8


def test_nan_state_is_a_failure_status_not_an_exception():
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    z0 = z0.copy()
    z0[1] = np.nan
    r = make_solver("ipopt").solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    assert not r.success and r.status


def test_infeasible_bound_is_a_failure_status():
    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    solver = make_solver("ipopt", {"max_iter": 100})
    r1 = solver.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    r = solver.solve(pb.ocp, z0, P, Scalarization((0.0, 1.0), ((0, 0.5 * r1.J[0]),)), Guess(r1.Z, r1.U))
    assert not r.success
    assert r.status in {"Infeasible_Problem_Detected", "Maximum_Iterations_Exceeded", "Restoration_Failed"}


def test_failed_solves_never_stop_the_loop():
    pb = problem_for("paper-lo")
    log = run_closed_loop(pb, make_solver("ipopt", {"max_iter": 1}), steps=5)
    assert len(log.rows) == 6
    assert all(not r["success"] and r["status"].startswith("stage 1") for r in log.rows[:-1])
    for r in log.rows[:-1]:  # the fallback input is clipped to the bounds
        assert abs(r["Fu"]) <= 500 and 0 <= r["vs"] <= 2
