"""The do-mpc backend: do-mpc's MPC on the same problem, against IPOPT (tol 1e-10), closed loop, CLI."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from bench.kkt import kkt_report
from problems.ocp import Guess, Scalarization
from solvers import backend, make_solver
from tests.helpers import problem_for

TIGHT = {"tol": 1e-10}
RECORD = backend("do-mpc")
pytestmark = pytest.mark.skipif(RECORD.availability() is not None, reason=str(RECORD.availability()))


def _gap(f, ref):
    return (f - ref) / max(1.0, abs(ref))


def _agrees(pb, z0, P, scal, r, ref):
    """Same answer as the reference: objective gap within agreement_tol, a KKT point, same multipliers."""
    assert r.success, r.status
    assert abs(_gap(r.objective, ref.objective)) <= RECORD.agreement_tol, (r.objective, ref.objective)
    assert kkt_report(pb.ocp, z0, P, scal, r.U, r.nu if len(r.nu) else None).worst <= 1e-6  # its ν included
    np.testing.assert_array_equal(r.Z[0], z0)
    np.testing.assert_allclose(r.Z, pb.ocp.rollout(z0, r.U), atol=1e-8)
    np.testing.assert_allclose(r.U, ref.U, rtol=0, atol=1e-6 * max(1.0, np.abs(ref.U).max()))
    scale = max(1.0, np.abs(ref.lam_dyn).max())
    np.testing.assert_allclose(r.lam_dyn, ref.lam_dyn, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(r.lam_u, ref.lam_u, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(r.lam_z, ref.lam_z, rtol=0, atol=1e-6 * scale)
    assert len(r.nu) == len(scal.bounds)
    np.testing.assert_allclose(r.nu, ref.nu, rtol=1e-6, atol=1e-9)
    assert set(r.stats) <= set(RECORD.stats)


@pytest.mark.parametrize("name", ["paper-ws", "paper-lo", "paper-ws-terminal", "circle-ws", "authors-lo"])
def test_single_solves_cold_and_warm_match_ipopt(name):
    pb = problem_for(name)
    z0, P, cold = pb.start()
    ipopt, dompc = make_solver("ipopt", TIGHT), make_solver("do-mpc", TIGHT)
    scals = []
    if pb.scenario.formulation == "ws":
        a = pb.logistic_alpha(z0[:7])
        scals.append(Scalarization((a, 1 - a)))
    scals.append(Scalarization((1.0, 0.0)))
    for scal in scals:
        ref = ipopt.solve(pb.ocp, z0, P, scal, cold)
        _agrees(pb, z0, P, scal, dompc.solve(pb.ocp, z0, P, scal, cold), ref)
        warm = ref.as_guess().shifted()  # a closed-loop start: the plan shifted, multipliers carried
        _agrees(pb, z0, P, scal, dompc.solve(pb.ocp, z0, P, scal, warm), ipopt.solve(pb.ocp, z0, P, scal, warm))
    # LO stage 2: J1 ≤ δ on do-mpc's accumulated-cost state, from the stage-1 solution, then warm.
    r1 = ipopt.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    lo = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(r1.J[0])),))
    start = Guess(r1.Z, r1.U)
    ref = ipopt.solve(pb.ocp, z0, P, lo, start)
    r = dompc.solve(pb.ocp, z0, P, lo, start)
    _agrees(pb, z0, P, lo, r, ref)
    assert r.nu[0] > 0 and abs(r.J[0] - lo.bounds[0][1]) <= 1e-6 * lo.bounds[0][1]  # active
    warm = ref.as_guess().shifted()
    _agrees(pb, z0, P, lo, dompc.solve(pb.ocp, z0, P, lo, warm), ipopt.solve(pb.ocp, z0, P, lo, warm))


def test_state_bounds_and_their_multipliers():
    """(39) with ṡ ≤ 0.3 active: do-mpc's state bounds give IPOPT's solution and bound multipliers."""
    pb = problem_for("paper-ws")
    conv = replace(pb.scenario.conventions, path_dynamics="second-order", vs_max=0.3)
    pb = problem_for("paper-ws", conventions=conv)
    z0, P, cold = pb.start()
    scal = Scalarization((0.6, 0.4))
    ref = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, scal, cold)
    r = make_solver("do-mpc", TIGHT).solve(pb.ocp, z0, P, scal, cold)
    assert np.isclose(r.Z[1:, 7], 0.3, atol=1e-7).any() and np.abs(r.lam_z).max() > 0
    _agrees(pb, z0, P, scal, r, ref)


def test_closed_loop_matches_ipopt():
    """paper-ws, 30 steps at the default tol 1e-8: the same trajectory as the ipopt backend."""
    pb = problem_for("paper-ws")
    logs = [run_closed_loop(pb, make_solver(name), steps=30) for name in ("ipopt", "do-mpc")]
    for log in logs:
        assert all(row["success"] for row in log.rows[:-1])
    ref, got = (log.table() for log in logs)
    assert np.hypot(ref["x"] - got["x"], ref["y"] - got["y"]).max() <= 1e-6
    for column in ("psi", "u", "v", "r", "s"):
        np.testing.assert_allclose(got[column], ref[column], rtol=0, atol=1e-6)
    solver_s = got["stat_solver_s"].iloc[:-1]
    assert (solver_s > 0).all() and (solver_s <= got["solve_time_s"].iloc[:-1]).all()


def test_lo_closed_loop_matches_ipopt():
    pb = problem_for("paper-lo")
    logs = [run_closed_loop(pb, make_solver(name), steps=8) for name in ("ipopt", "do-mpc")]
    ref, got = (log.table() for log in logs)
    assert got["success"].iloc[:-1].all()
    assert np.hypot(ref["x"] - got["x"], ref["y"] - got["y"]).max() <= 1e-6
    np.testing.assert_allclose(got["nu"].iloc[:-1], ref["nu"].iloc[:-1], rtol=1e-5)


def test_time_limit_gives_timeout():
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    r = make_solver("do-mpc", {"time_limit": 1e-6}).solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    assert r.status == "timeout" and not r.success


def test_record():
    assert RECORD.requires == ("do_mpc",)
    caps = RECORD.capabilities
    assert caps.objective_bounds and caps.state_bounds and caps.multipliers and not caps.rti
    assert set(RECORD.stats) == {"solver_s", "build_s"}
    assert RECORD.options.has("tol") and RECORD.options.has("time_limit")


def test_module_imports_without_do_mpc():
    """The registry imports every solver module: this one must not import do_mpc itself."""
    code = "import sys, solvers.dompc; assert 'do_mpc' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cli_json_is_clean():
    """do-mpc warns on import and prints: stdout still carries only the JSON."""
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "solve", "paper-ws", "--solver", "do-mpc", "--json"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["solver"] == "do-mpc" and out["success"]
    assert "opcua" not in proc.stderr and "approximateMPC" not in proc.stderr and "rterm" not in proc.stderr


def test_terminal_inequality_is_imposed():
    """terminal = "lqr": g_N(z_N, p_N) ≤ 0 added to do-mpc's NLP (prepare_nlp, nlp_cons, create_nlp)."""
    try:
        pb = problem_for("paper-lo-terminal", terminal="lqr")
    except TypeError:
        pytest.skip("no LQR terminal set in this tree")
    ocp = pb.ocp
    z0, P, cold = pb.start()
    scal = Scalarization((1.0, 0.0))
    r = make_solver("do-mpc", TIGHT).solve(ocp, z0, P, scal, cold)
    assert r.success, r.status
    assert np.asarray(ocp.terminal_inequality(r.Z[-1], P[-1])).max() <= 1e-8
    assert kkt_report(ocp, z0, P, scal, r.U).worst <= 1e-6
