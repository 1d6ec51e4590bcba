"""CasADi's sqpmethod (casadi-sqp) against IPOPT: single solves on every built-in scenario, the closed loop,
Theorem 1's ν, HPIPM on the staged NLP, and its stopping rule (a tiny step is a success only at a KKT point)."""

import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from bench.kkt import kkt_report
from bench.theorem1 import theorem1_case
from problems.errors import ScenarioError
from problems.ocp import Guess, Scalarization
from problems.scenario import builtin_names
from solvers import backend, make_solver
from tests.helpers import problem_for

pytestmark = pytest.mark.skipif(backend("casadi-sqp").availability() is not None, reason="no sqpmethod/qrqp")

TIGHT = {"tol": 1e-10}
AGREEMENT = backend("casadi-sqp").agreement_tol
# Where the SQP converges on every solve below (measured). On the others (terminal equalities: the
# cold start is far from feasible) the ℓ1-merit line search often ends on a tiny step at a non-KKT
# point: those solves must then say so (success False), and get a time limit to bound the test.
RELIABLE = {"paper-ws", "paper-lo", "authors-ws", "authors-lo", "line-lo", "circle-ws", "figure8-ws",
            "waypoints-ws"}


@pytest.fixture(scope="module")
def reference():
    """IPOPT's tight WS, LO stage 1 and LO stage 2 solutions per scenario, computed once."""
    cache = {}

    def get(name):
        if name not in cache:
            pb = problem_for(name)
            z0, P, cold = pb.start()
            ipopt = make_solver("ipopt", TIGHT)
            a = pb.logistic_alpha(z0[:7])
            ws = Scalarization((a, 1 - a))
            r_ws = ipopt.solve(pb.ocp, z0, P, ws, cold)
            r1 = ipopt.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
            lo = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(r1.J[0])),))
            r2 = ipopt.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
            assert r_ws.success and r1.success and r2.success
            cache[name] = (pb, z0, P, cold, ws, r_ws, r1, lo, r2)
        return cache[name]

    return get


def check(pb, z0, P, scal, r, ref, required):
    """A success is IPOPT's objective or a KKT point no worse than IPOPT's; where required it must succeed."""
    assert r.success or not required, r.status
    if not r.success:
        return
    np.testing.assert_array_equal(r.Z[0], z0)
    gap = (r.objective - ref.objective) / max(1.0, abs(ref.objective))
    if abs(gap) > AGREEMENT:  # another local minimum of the nonconvex problem: it must be a KKT point
        mine = kkt_report(pb.ocp, z0, P, scal, r.U, r.nu if scal.bounds else None).worst
        assert mine <= max(1e-6, kkt_report(pb.ocp, z0, P, scal, ref.U, ref.nu if scal.bounds else None).worst), gap
    elif scal.bounds and ref.nu[0] > 1e-6:
        np.testing.assert_allclose(r.nu, ref.nu, rtol=1e-5)


@pytest.mark.parametrize("name", builtin_names())
def test_single_solves_cold_and_warm(reference, name):
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference(name)
    required = name in RELIABLE
    solver = make_solver("casadi-sqp", TIGHT if required else {**TIGHT, "time_limit": 3.0})
    for scal, guess, ref in (
        (ws, cold, r_ws),
        (Scalarization((1.0, 0.0)), cold, r1),
        (lo, Guess(r1.Z, r1.U), r2),  # LO stage 2 from the stage-1 solution
    ):
        check(pb, z0, P, scal, solver.solve(pb.ocp, z0, P, scal, guess), ref, required)
    for scal, ref in ((ws, r_ws), (lo, r2)):  # warm from IPOPT's solution and multipliers: it stays there
        s = solver.solve(pb.ocp, z0, P, scal, ref.as_guess())
        check(pb, z0, P, scal, s, ref, required=True)
        assert s.iterations <= 2 and np.max(np.abs(s.U - ref.U)) <= 1e-6 * max(1.0, np.max(np.abs(ref.U)))


def test_multipliers_in_the_ipopt_conventions(reference):
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-lo")
    solver = make_solver("casadi-sqp", TIGHT)
    for scal, guess, ref in ((ws, cold, r_ws), (lo, Guess(r1.Z, r1.U), r2)):
        s = solver.solve(pb.ocp, z0, P, scal, guess)
        assert s.success, s.status
        scale = max(1.0, np.max(np.abs(ref.lam_dyn)))
        assert np.max(np.abs(s.lam_dyn - ref.lam_dyn)) <= 1e-6 * scale
        assert np.max(np.abs(s.lam_u - ref.lam_u)) <= 1e-6 * scale
        assert s.stats["kkt"] <= 1e-6 and 0 < s.stats["qp_s"] <= s.stats["solver_s"] <= s.solve_time_s
    np.testing.assert_allclose(s.nu, r2.nu, rtol=1e-6)


def test_hpipm_solves_the_staged_nlp(reference):
    """qp_solver = "hpipm": the running-sum NLP with its stage sizes; the same answers and multipliers."""
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-lo")
    solver = make_solver("casadi-sqp", {**TIGHT, "qp_solver": "hpipm"})
    for scal, guess, ref in ((ws, cold, r_ws), (lo, Guess(r1.Z, r1.U), r2)):
        s = solver.solve(pb.ocp, z0, P, scal, guess)
        check(pb, z0, P, scal, s, ref, required=True)
    ocp = pb.ocp
    assert solver.nlpsol(ocp, (0,)).size1_in(0) == (ocp.N + 1) * (ocp.nx + 1) + ocp.N * ocp.nu  # z̃ = (z, c)


def test_osqp_is_refused_with_the_reason():
    with pytest.raises(ScenarioError, match=r"solver\.qp_solver: osqp cannot take these QPs.*indefinite"):
        make_solver("casadi-sqp", {"qp_solver": "osqp"})


def test_a_tiny_step_is_a_success_only_at_a_kkt_point(reference):
    """sqpmethod stops on a QP step below min_step_size also far from a solution (a terminal equality)."""
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-ws")
    s = make_solver("casadi-sqp", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    assert s.success and s.stats["kkt"] <= 1e-6
    pb5 = problem_for("authors-lo-section5")
    z0, P, cold = pb5.start()
    s = make_solver("casadi-sqp", {**TIGHT, "time_limit": 10.0}).solve(pb5.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    assert not s.success
    assert s.status == "timeout" or s.stats["kkt"] > 1e-6


def test_closed_loop_paper_ws_matches_ipopt():
    pb = problem_for("paper-ws")
    ref = run_closed_loop(pb, make_solver("ipopt", TIGHT), steps=30)
    log = run_closed_loop(pb, make_solver("casadi-sqp", TIGHT), steps=30)
    assert all(r["success"] for r in log.rows[:-1])
    for key in ("x", "y"):
        np.testing.assert_allclose(log.column(key), ref.column(key), rtol=0, atol=1e-6)
    step = log.rows[2]
    assert {"solver_s", "qp_s", "eval_s", "kkt", "build_s"} <= {k[5:] for k in step if k.startswith("stat_")}


def test_theorem1_case1_nu_agrees_with_ipopt():
    pb = problem_for("paper-lo")
    ref = theorem1_case(pb, make_solver("ipopt", TIGHT), 1000.0)
    case = theorem1_case(pb, make_solver("casadi-sqp", TIGHT), 1000.0)
    assert case["lo_success"] and case["active"] and case["nu_source"] == "solver"
    assert case["nu"] == pytest.approx(ref["nu"], rel=1e-6)
    assert case["kkt_ws_at_lo"] <= 1e-6 and case["warm"]["success"] and case["warm"]["rel_dU"] <= 1e-6


def test_closed_loop_paper_lo_matches_ipopt():
    """Each LO stage 2 starts at the stage-1 minimiser (J_1 = δ − ε, the linearised bound degenerate)
    with the previous stage 2's ν > 0. Passed on to qrqp, that ν held the inactive row active and the
    QP stalled at a zero step from step 8 on (Search_Direction_Becomes_Too_Small, optimality error ~1e2)."""
    pb = problem_for("paper-lo")
    ref = run_closed_loop(pb, make_solver("ipopt", TIGHT), steps=12)
    log = run_closed_loop(pb, make_solver("casadi-sqp", TIGHT), steps=12)
    assert [r["status"] for r in log.rows[:-1] if not r["success"]] == []
    assert all(r["stat_kkt"] <= 1e-6 for r in log.rows[:-1])
    for key in ("x", "y"):
        np.testing.assert_allclose(log.column(key), ref.column(key), rtol=0, atol=1e-6)
