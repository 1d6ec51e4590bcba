"""FATROP (CasADi nlpsol) against IPOPT: single solves on every built-in scenario, the closed loop,
Theorem 1's ν, the stage structure it is given, its bounds, the warm ν it takes as weight and its options."""

import casadi as ca
import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from bench.kkt import kkt_report
from bench.theorem1 import theorem1_case
from problems.errors import ScenarioError
from problems.ocp import Guess, Scalarization
from problems.scenario import builtin_names
from solvers import backend, make_solver
from solvers.nlpsol.build import multiple_shooting
from solvers.nlpsol.fatrop import tightened
from tests.helpers import problem_for

pytestmark = pytest.mark.skipif(backend("fatrop").availability() is not None, reason="no fatrop plugin")

TIGHT = {"tol": 1e-10}
AGREEMENT = backend("fatrop").agreement_tol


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


def assert_agrees(pb, z0, P, scal, r, ref):
    """Success, within the input bounds exactly, and IPOPT's objective or a KKT point no worse than IPOPT's."""
    assert r.success, r.status
    np.testing.assert_array_equal(r.Z[0], z0)
    ocp = pb.ocp
    assert np.all(r.U <= ocp.ubu) and np.all(r.U >= ocp.lbu)  # FATROP's bound relaxation undone
    gap = (r.objective - ref.objective) / max(1.0, abs(ref.objective))
    if abs(gap) > AGREEMENT:  # another local minimum of the nonconvex problem: it must be a KKT point
        mine = kkt_report(ocp, z0, P, scal, r.U, r.nu if scal.bounds else None).worst
        assert mine <= max(1e-6, kkt_report(ocp, z0, P, scal, ref.U, ref.nu if scal.bounds else None).worst), gap


@pytest.mark.parametrize("name", builtin_names())
def test_single_solves_cold_and_warm_match_ipopt(reference, name):
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference(name)
    solver = make_solver("fatrop", TIGHT)
    assert_agrees(pb, z0, P, ws, solver.solve(pb.ocp, z0, P, ws, cold), r_ws)
    f1 = solver.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    assert_agrees(pb, z0, P, Scalarization((1.0, 0.0)), f1, r1)
    f2 = solver.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))  # LO stage 2 from the stage-1 solution
    assert_agrees(pb, z0, P, lo, f2, r2)
    assert f2.J[0] <= lo.bounds[0][1] * (1 + 1e-12)  # J1 ≤ δ exactly: the relaxation undone on it too
    if r2.nu[0] > 1e-6 and abs(f2.objective - r2.objective) <= AGREEMENT * max(1.0, abs(r2.objective)):
        np.testing.assert_allclose(f2.nu, r2.nu, rtol=1e-5)  # ν of L = f + ν (J1 − δ), from the running sum
    for scal, ref in ((ws, r_ws), (lo, r2)):  # warm: from IPOPT's solution (FATROP takes its primal part)
        assert_agrees(pb, z0, P, scal, solver.solve(pb.ocp, z0, P, scal, ref.as_guess()), ref)


def test_multipliers_in_the_ipopt_conventions(reference):
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-lo")
    solver = make_solver("fatrop", TIGHT)
    for scal, guess, ref in ((ws, cold, r_ws), (lo, Guess(r1.Z, r1.U), r2)):
        f = solver.solve(pb.ocp, z0, P, scal, guess)
        scale = max(1.0, np.max(np.abs(ref.lam_dyn)))
        assert np.max(np.abs(f.lam_dyn - ref.lam_dyn)) <= 1e-6 * scale  # z_0 = x̂ and the gaps
        assert np.max(np.abs(f.lam_u - ref.lam_u)) <= 1e-6 * scale  # > 0 at the upper bound
        assert np.all(f.lam_z == 0.0)
    assert kkt_report(pb.ocp, z0, P, lo, f.U, f.nu).worst <= 1e-6


def test_the_stage_structure_is_given_and_checked(reference):
    """FATROP gets N, nx, nu, ng explicitly and reports them; a wrong structure is an error, not a dense solve."""
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-lo")
    ocp = pb.ocp
    solver = make_solver("fatrop", TIGHT)
    solver.solve(ocp, z0, P, lo, Guess(r1.Z, r1.U))
    stats = solver.nlpsol(ocp, (0,)).stats()
    assert stats["N"] == ocp.N and stats["nx"] == [ocp.nx + 1] * (ocp.N + 1)  # z̃ = (z, c): the running sum
    assert stats["nu"] == [ocp.nu] * ocp.N + [0] and stats["ng"] == [0] * ocp.N + [1]  # J1 ≤ δ at stage N
    dense = multiple_shooting(ocp, (0,))  # J1 ≤ δ as one row over every stage: no stage structure
    sums = multiple_shooting(ocp, (0,), running_sums=True)
    early = {**sums.structure(), "ng": [0] * (ocp.N - 1) + [1, 0]}  # the stage-N row claimed by stage N−1
    for nlp, structure in ((dense, dense.structure()), (sums, early)):
        with pytest.raises(RuntimeError, match="structure"):
            ca.nlpsol("f", "fatrop", nlp.problem, {"structure_detection": "manual", **structure})


def test_bounds_are_tightened_by_fatrops_relaxation():
    lb, ub = tightened(np.array([-500.0, 0.0, 1.0, -np.inf, 2.0]), np.array([500.0, 2.0, 1.0, 1e6, 2.0 + 1e-9]))
    np.testing.assert_allclose(lb[:2] - 1e-8 * np.maximum(1, np.abs(lb[:2])), [-500.0, 0.0], rtol=1e-15, atol=1e-18)
    np.testing.assert_allclose(ub[:2] + 1e-8 * np.maximum(1, np.abs(ub[:2])), [500.0, 2.0], rtol=1e-15)
    assert lb[2] == ub[2] == 1.0 and lb[3] == -np.inf  # an equality and an infinite bound are kept
    assert ub[3] == 1e6 - 1e-4  # the relaxation is capped at 1e-4 (constr_viol_tol)
    assert (lb[4], ub[4]) == (2.0, 2.0 + 1e-9)  # narrower than the relaxation: kept


def test_closed_loop_paper_ws_matches_ipopt():
    pb = problem_for("paper-ws")
    ref = run_closed_loop(pb, make_solver("ipopt", TIGHT), steps=30)
    log = run_closed_loop(pb, make_solver("fatrop", TIGHT), steps=30)
    assert all(r["success"] for r in log.rows[:-1])
    for key in ("x", "y"):
        np.testing.assert_allclose(log.column(key), ref.column(key), rtol=0, atol=1e-6)
    step = log.rows[2]  # steps 0 and 1 build the cold and the warm solver
    assert {"solver_s", "eval_s", "riccati_s", "build_s"} <= {k[5:] for k in step if k.startswith("stat_")}
    assert 0 < step["stat_solver_s"] <= step["solve_time_s"] and step["stat_build_s"] == 0.0


def test_warm_lo_stage2_takes_nu_as_weight_and_reports_the_problems_nu(reference):
    """LO stage 2 as the controller starts it: the stage-1 minimiser with the stage-2 multipliers.

    ν̂ = nu_shift·ν goes into the weights; the kept pass reports ν = ν̂ + μ, IPOPT's ν, and J2.
    A ν̂ above the solution's ν leaves J1 ≤ δ inactive: that pass is not kept, the plain one is.
    """
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-lo")
    assert r2.nu[0] > 1e-6
    solver = make_solver("fatrop", TIGHT)
    warm = Guess(r1.Z, r1.U, r2.lam_dyn, r2.lam_u, r2.lam_z, r2.nu)
    f = solver.solve(pb.ocp, z0, P, lo, warm)
    assert_agrees(pb, z0, P, lo, f, r2)
    assert f.stats["passes"] == 1 and f.J[0] <= lo.bounds[0][1] * (1 + 1e-12)
    assert f.objective == pytest.approx(f.J[1], rel=1e-15)  # J2 alone: the weight ν̂ is not in it
    np.testing.assert_allclose(f.nu, r2.nu, rtol=1e-5)
    over = solver.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U, r2.lam_dyn, r2.lam_u, r2.lam_z, 10 * r2.nu))
    plain = make_solver("fatrop", {**TIGHT, "nu_shift": 0.0}).solve(pb.ocp, z0, P, lo, warm)
    assert over.stats["passes"] == 2 and plain.stats["passes"] == 1
    assert over.success and over.iterations > plain.iterations  # both passes counted
    np.testing.assert_array_equal(over.U, plain.U)
    np.testing.assert_array_equal(over.nu, plain.nu)


def test_closed_loop_lo_at_n20_has_no_failed_steps():
    """paper-lo at N = 20: from ν = 0 the warm LO stage 2 failed (Line_Search_Failed at steps 19 and 29 of 60;
    at N ≥ 25 FATROP's restoration phase then hangs); with the warm ν as weight every step succeeds."""
    log = run_closed_loop(problem_for("paper-lo", horizon=20), make_solver("fatrop"), steps=60)
    failed = [(k, r["status"]) for k, r in enumerate(log.rows[:-1]) if not r["success"]]
    assert failed == []
    assert log.status == "completed"


def test_theorem1_case1_nu_agrees_with_ipopt():
    pb = problem_for("paper-lo")
    ref = theorem1_case(pb, make_solver("ipopt", TIGHT), 1000.0)
    case = theorem1_case(pb, make_solver("fatrop", TIGHT), 1000.0)
    assert case["lo_success"] and case["active"] and case["nu_source"] == "solver"
    assert case["nu"] == pytest.approx(ref["nu"], rel=1e-6)
    assert case["kkt_ws_at_lo"] <= 1e-6 and case["warm"]["success"] and case["warm"]["rel_dU"] <= 1e-6


def test_jit_solves_the_same_problem():
    """The compiled NLP functions (solvers/nlpsol/jit.py, cached on disk) give the same solution."""
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    ws = Scalarization((0.6, 0.4))
    plain = make_solver("fatrop", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    jit = make_solver("fatrop", {**TIGHT, "jit": True}).solve(pb.ocp, z0, P, ws, cold)
    assert jit.success and jit.iterations == plain.iterations
    np.testing.assert_allclose(jit.U, plain.U, rtol=1e-9, atol=1e-9)
    assert jit.stats["build_s"] > 0


@pytest.mark.parametrize("name", ["fatrop", "casadi-sqp", "ipopt"])
def test_time_limit_gives_timeout_and_the_loop_goes_on(name):
    """FATROP: checked after the solve; sqpmethod: between iterations; IPOPT: its max_wall_time."""
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    r = make_solver(name, {"time_limit": 1e-9}).solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    assert r.status == "timeout" and not r.success
    log = run_closed_loop(pb, make_solver(name, {"time_limit": 1e-9}), steps=2)
    assert [row["status"] for row in log.rows[:-1]] == ["timeout"] * 2


def test_running_sums_are_the_objective(reference):
    """(6): c_N + ℓ_N is J_j, term by term as problems/ocp.py sums it."""
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-lo")
    nlp = multiple_shooting(pb.ocp, (0, 1), running_sums=True)
    sums = nlp.running(r2.Z.T, r2.U.T, P.T)[0]
    J = pb.ocp.evaluate(r2.Z, r2.U, P)
    assert sums.shape == (2, pb.ocp.N + 1) and np.all(sums[:, 0] == 0)
    assert np.all(np.diff(sums, axis=1) >= 0) and np.all(sums[:, -1] <= J) and np.all(sums[:, -1] > 0.5 * J)
    args = nlp.arguments(z0, P, Scalarization((0.0, 1.0), ((0, J[0]), (1, J[1]))), r2.as_guess(), False)
    g = np.asarray(ca.Function("g", [nlp.problem["x"], nlp.problem["p"]], [nlp.problem["g"]])(args["x0"], args["p"]))
    np.testing.assert_allclose(g[-2:].ravel(), args["ubg"][-2:], rtol=1e-12)  # σ (c_N + ℓ_N) = σ J


def test_options_are_validated_and_failures_are_statuses():
    with pytest.raises(ScenarioError, match="solver.mu_init"):
        make_solver("fatrop", {"mu_init": 0.0})
    with pytest.raises(ScenarioError, match="solver.max_iter"):
        make_solver("fatrop", {"max_iter": 0})
    with pytest.raises(ScenarioError, match="solver.nu_shift"):
        make_solver("fatrop", {"nu_shift": 1.0})
    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    solver = make_solver("fatrop", {"max_iter": 3})
    r = solver.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    assert not r.success and r.status == "Maximum_Iterations_Exceeded"
    bad = z0.copy()
    bad[1] = np.nan
    assert not make_solver("fatrop").solve(pb.ocp, bad, P, Scalarization((0.5, 0.5)), cold).success
