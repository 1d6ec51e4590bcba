"""The SQP backends agree with IPOPT, with the problem's own KKT check, and with each other."""

import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from bench.kkt import kkt_report
from problems.errors import ScenarioError
from problems.ocp import Guess, Scalarization
from solvers import make_solver
from solvers.sqp.qp import make_qp
from tests.helpers import problem_for

TIGHT = {"tol": 1e-10}
NATIVE = ["clarabel", "piqp"]


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / max(1.0, np.max(np.abs(b))))


@pytest.fixture(scope="module")
def reference():
    """IPOPT's tight solutions (WS, LO stage 1 and 2) per scenario, computed once."""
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


@pytest.mark.parametrize("qp", NATIVE)
@pytest.mark.parametrize("name", ["paper-ws", "paper-lo", "circle-ws"])
def test_matches_ipopt_and_the_problems_kkt(reference, name, qp):
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference(name)
    solver = make_solver(f"sqp-{qp}", TIGHT)
    s = solver.solve(pb.ocp, z0, P, ws, cold)
    assert s.success, s.status
    assert _rel(s.U, r_ws.U) <= 1e-6
    assert kkt_report(pb.ocp, z0, P, ws, s.U).worst <= 1e-6
    np.testing.assert_array_equal(s.Z[0], z0)
    # Multipliers in the IPOPT backend's sign conventions.
    assert _rel(s.lam_dyn, r_ws.lam_dyn) <= 1e-6 and _rel(s.lam_u, r_ws.lam_u) <= 1e-6
    s1 = solver.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    assert s1.success and _rel(s1.U, r1.U) <= 1e-6
    s2 = solver.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
    assert s2.success, s2.status
    assert _rel(s2.U, r2.U) <= 1e-6
    assert r2.nu[0] > 0  # J1 ≤ δ is active: ν must match
    np.testing.assert_allclose(s2.nu, r2.nu, rtol=1e-4)
    assert kkt_report(pb.ocp, z0, P, lo, s2.U, s2.nu).worst <= 1e-6


def test_cone_multiplier_is_the_objective_bound_multiplier(reference):
    """The second-order cone's dual z_t / (2√δ) at the LO solution is IPOPT's ν."""
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-lo")
    solver = make_solver("sqp-clarabel", {"tol": 1e-10, "cone_switch": 0.0, "max_iter": 1})
    solver.capture = []
    solver.solve(pb.ocp, z0, P, lo, Guess(r2.Z, r2.U, r2.lam_dyn, r2.lam_u, r2.lam_z, r2.nu * 1.01))
    structure, data, sol = solver.capture[0]
    assert structure.cone_sizes and sol.success
    assert np.max(np.abs(sol.d)) <= 1e-5 * np.max(np.abs(r2.U))  # at the solution the step is (nearly) zero
    np.testing.assert_allclose(sol.nu, r2.nu, rtol=1e-4)


def _qp_residual(s, data, sol):
    """Stationarity and feasibility of a QP solution, computed from the QPData alone (relative)."""
    nv, nx, N = s.nv, s.nx, s.N
    d, y = sol.d, sol.y.reshape(N + 1, nx)
    v, vN = d[: N * nv].reshape(N, nv), d[N * nv :]
    grad = np.concatenate([np.einsum("kij,kj->ki", data.H, v).ravel(), data.HN @ vN]) + data.q
    cons = np.zeros(s.n)
    iz = np.array([np.arange(k * nv, k * nv + nx) for k in range(N + 1)])
    iu = np.array([np.arange(k * nv + nx, (k + 1) * nv) for k in range(N)])
    cons[iz] += y
    cons[iz[:-1]] -= np.einsum("kij,ki->kj", data.A, y[1:])
    cons[iu] -= np.einsum("kij,ki->kj", data.B, y[1:])
    cons += sol.lam_b
    for nu, r, J, JN in zip(sol.nu, data.cone_r, data.cone_J, data.cone_JN):
        Jd = np.concatenate([np.einsum("kri,ki->kr", J, v).ravel(), JN @ vN])
        Jt_v = np.concatenate([np.einsum("kri,kr->ki", J, (r[: N * J.shape[1]] + Jd[: N * J.shape[1]]).reshape(N, -1)).ravel(),
                               JN.T @ (r[N * J.shape[1] :] + Jd[N * J.shape[1] :])])
        cons += 2 * nu * Jt_v
    if data.lin_g is not None:
        cons += sol.nu[len(data.cone_r) :] @ data.lin_g
    z = d[iz]
    eq = np.concatenate([z[0] - data.b[:nx], (z[1:] - np.einsum("kij,kj->ki", data.A, z[:-1])
                                              - np.einsum("kij,kj->ki", data.B, d[iu])).ravel() - data.b[nx:]])
    scale = max(1.0, np.max(np.abs(data.q)), np.max(np.abs(cons - sol.lam_b)))
    return float(np.max(np.abs(grad + cons)) / scale), float(np.max(np.abs(eq)) / max(1.0, np.max(np.abs(data.b))))


@pytest.mark.parametrize("native,modelled,bound,which", [
    (native, modelled, "linear", which)
    for native, modelled in (("clarabel", "cvxpy-clarabel"), ("piqp", "cvxpy-piqp"), ("piqp", "cvxpy-osqp"))
    for which in ("ws", "lo")
] + [("clarabel", "cvxpy-clarabel", "cone", "lo")])
def test_native_and_cvxpy_assembly_solve_the_same_qp(reference, native, modelled, bound, which):
    """Both assemblies solve the QP that QPData defines (its KKT residual, computed here), and agree.

    The solutions agree to the QP solvers' accuracy on these ill-conditioned subproblems:
    measured up to 4e-6 relative in d with PIQP, 4e-7 with Clarabel (not the 1e-8 aimed at), and
    ~3e-4 with the cone, where Clarabel stops at "AlmostSolved" on both assemblies.
    """
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-lo")
    solver = make_solver(f"sqp-{native}", {"max_iter": 3, "qp_tol": 1e-10, "objective_bound": bound,
                                             "cone_switch": 0.0, "qp_form": "sparse"})
    solver.capture = []
    if which == "ws":
        solver.solve(pb.ocp, z0, P, ws, cold)
    else:
        solver.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
    assert len(solver.capture) == 3
    agree = 1e-3 if bound == "cone" else 1e-5
    for structure, data, sol in solver.capture:
        other = make_qp(modelled, structure, 1e-10, 500).solve(data)
        assert sol.success and other.success
        for x in (sol, other):
            stat, eq = _qp_residual(structure, data, x)
            # Clarabel stops at AlmostSolved on the cone, cvxpy's canonicalisation of it at optimal_inaccurate.
            limit = 1e-7 if bound != "cone" else (1e-5 if x is sol else 1e-4)
            assert stat <= limit and eq <= 1e-8, (stat, eq)
        assert np.max(np.abs(other.d - sol.d)) / max(1.0, np.max(np.abs(sol.d))) <= agree
        np.testing.assert_allclose(other.nu, sol.nu, rtol=agree, atol=1e-9)


@pytest.mark.parametrize("name", ["sqp-clarabel", "sqp-piqp"])
def test_closed_loop_tracks_ipopt(name):
    pb = problem_for("paper-ws")
    ref = run_closed_loop(pb, make_solver("ipopt"))
    log = run_closed_loop(pb, make_solver(name))
    assert len(log.rows) == len(ref.rows) == 201
    assert all(r["success"] for r in log.rows[:-1])
    d = np.column_stack([log.column("x") - ref.column("x"), log.column("y") - ref.column("y")])
    assert np.sqrt(np.mean(np.sum(d**2, axis=1))) < 1e-4
    assert "stat_qp_s" in log.rows[0] and "stat_kkt" in log.rows[0]
    # The QP solver's own time lies within the QPs' time, which lies within the solve's.
    for r in log.rows[:-1]:
        assert 0 < r["stat_qp_solver_s"] <= r["stat_qp_s"] <= r["solve_time_s"]


def test_rti_mode_is_one_qp_per_step():
    pb = problem_for("paper-ws")
    log = run_closed_loop(pb, make_solver("sqp-clarabel", {"mode": "rti"}), steps=60)
    assert all(r["success"] and r["iterations"] == 1 for r in log.rows[:-1])
    err = [pb.path_error(np.array([r[k] for k in ("x", "y", "psi", "u", "v", "r", "s")])) for r in log.rows[-10:]]
    assert max(err) < 0.1  # it still follows the path


def test_cold_start_n80_converges_to_ipopts_solution():
    pb = problem_for("paper-ws", horizon=80)
    z0, P, cold = pb.start()
    ws = Scalarization((0.5, 0.5))
    r = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    s = make_solver("sqp-clarabel", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    assert r.success and s.success, s.status
    assert _rel(s.U, r.U) <= 1e-6


def test_cold_start_n160_converges_to_a_kkt_point():
    """At N = 160 SQP and IPOPT reach different local minima from the cold start (SQP's is cheaper)."""
    pb = problem_for("paper-ws", horizon=160)
    z0, P, cold = pb.start()
    ws = Scalarization((0.5, 0.5))
    s = make_solver("sqp-clarabel", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    assert s.success, s.status
    # The single-shooting check of kkt_report loses accuracy over 160 stages (IPOPT's own
    # solution scores ~3e-6 there): IPOPT started at SQP's point confirms it instead.
    confirm = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, ws, s.as_guess())
    assert confirm.success and _rel(confirm.U, s.U) <= 1e-6
    r = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    assert r.success and s.objective <= r.objective * (1 + 1e-9)


@pytest.mark.parametrize("qp", NATIVE)
def test_nan_state_is_a_failure_status(qp):
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    z0 = z0.copy()
    z0[1] = np.nan
    r = make_solver(f"sqp-{qp}").solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    assert not r.success and r.status


@pytest.mark.parametrize("qp", NATIVE)
def test_infeasible_objective_bound_is_a_failure_status(reference, qp):
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference("paper-lo")
    bad = Scalarization((0.0, 1.0), ((0, 0.5 * r1.J[0]),))
    r = make_solver(f"sqp-{qp}", {"max_iter": 30}).solve(pb.ocp, z0, P, bad, Guess(r1.Z, r1.U))
    assert not r.success and r.status


@pytest.mark.parametrize("options,key", [
    ({"tol": -1.0}, "solver.tol"), ({"mode": "fast"}, "solver.mode"), ({"bogus": 1}, "solver.bogus"),
    ({"max_iter": 0}, "solver.max_iter"), ({"hessian": "bfgs"}, "solver.hessian"),
])
def test_bad_options_name_the_key(options, key):
    with pytest.raises(ScenarioError) as err:
        make_solver("sqp-clarabel", options)
    assert err.value.field == key


def test_cone_needs_a_cone_solver():
    with pytest.raises(ScenarioError) as err:
        make_solver("sqp-piqp", {"objective_bound": "cone"})
    assert err.value.field == "solver.objective_bound"


def test_cached_model_and_qps_let_the_problem_go():
    """The per-OCP caches hold nothing that refers to the OCP: it is freed with its problem."""
    import gc
    import weakref

    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    lo = Scalarization((0.0, 1.0), ((0, 1e3),))
    for name in ("sqp-clarabel", "sqp-piqp"):
        assert make_solver(name, {"max_iter": 2}).solve(pb.ocp, z0, P, lo, cold).iterations >= 1
    ref = weakref.ref(pb.ocp)
    del pb
    gc.collect()
    assert ref() is None


@pytest.mark.parametrize("name", ["sqp-cvxpy-clarabel", "sqp-cvxpy-piqp"])
def test_the_cvxpy_routes_report_their_qp_solvers_time(name):
    """The solve times the QP solver reports to cvxpy: PIQP reports 0 unless asked to time itself."""
    log = run_closed_loop(problem_for("paper-ws"), make_solver(name), steps=3)
    for r in log.rows[:-1]:
        assert 0 < r["stat_qp_solver_s"] < r["stat_qp_s"] <= r["solve_time_s"]
