"""The control-optimal backend: python-control's solve_ocp (single shooting, SLSQP) against IPOPT (tol 1e-10).

Short horizons and few steps: every derivative is a finite difference through python-control's
rollouts, seconds per solve.
"""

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
from tests.helpers import SCENARIOS, problem_for

TIGHT = {"tol": 1e-10}
RECORD = backend("control-optimal")
pytestmark = pytest.mark.skipif(RECORD.availability() is not None, reason=str(RECORD.availability()))
N_SHORT = 4


def _gap(f, ref):
    return (f - ref) / max(1.0, abs(ref))


def _agrees(pb, z0, P, scal, r, ref):
    """The reference's answer: objective gap within agreement_tol, or a KKT point no worse than it."""
    assert r.success, r.status
    gap = _gap(r.objective, ref.objective)
    assert abs(gap) <= RECORD.agreement_tol or (gap < 0 and kkt_report(pb.ocp, z0, P, scal, r.U).worst <= 1e-6), gap
    np.testing.assert_array_equal(r.Z[0], z0)
    np.testing.assert_allclose(r.Z, pb.ocp.rollout(z0, r.U), atol=1e-12)  # single shooting: Z is the rollout
    assert np.all(r.U >= pb.ocp.lbu - 1e-9) and np.all(r.U <= pb.ocp.ubu + 1e-9)
    assert {"cost_evaluations", "constraint_evaluations", "simulations", "bound_violation", "passes"} <= set(r.stats)
    assert set(r.stats) <= set(RECORD.stats)


@pytest.mark.parametrize("name", ["paper-ws", "paper-lo", "circle-ws"])
def test_single_solves_agree_with_ipopt(name):
    pb = problem_for(name, horizon=N_SHORT)
    z0, P, cold = pb.start()
    ipopt, co = make_solver("ipopt", TIGHT), make_solver("control-optimal")
    scals = [Scalarization((1.0, 0.0))]
    if pb.scenario.formulation == "ws":
        a = pb.logistic_alpha(z0[:7])
        scals.insert(0, Scalarization((a, 1 - a)))
    for scal in scals:
        ref = ipopt.solve(pb.ocp, z0, P, scal, cold)
        _agrees(pb, z0, P, scal, co.solve(pb.ocp, z0, P, scal, cold), ref)
    warm = ref.as_guess().shifted()  # a closed-loop start: the previous plan shifted
    _agrees(pb, z0, P, scal, co.solve(pb.ocp, z0, P, scal, warm), ipopt.solve(pb.ocp, z0, P, scal, warm))
    # LO stage 2: J1 ≤ δ as a terminal constraint on the accumulated J1.
    r1 = ipopt.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    delta = pb.scenario.lo_delta(r1.J[0])
    lo = Scalarization((0.0, 1.0), ((0, delta),))
    ref = ipopt.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
    r = co.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
    _agrees(pb, z0, P, lo, r, ref)
    assert r.J[0] <= delta * (1 + 1e-6)
    # SLSQP's QP multiplier of J1 ≤ δ at its last iterate: a stat, not ν (1e-3 relative of the exact one).
    assert len(r.nu) == 0
    assert r.stats["slsqp_nu"] == pytest.approx(float(ref.nu[0]), rel=1e-2)


def test_state_bounds():
    """(39) with ṡ ≤ 0.3 active: a trajectory constraint on z_1 … z_{N−1} and the terminal set at z_N."""
    pb = problem_for("paper-ws", horizon=N_SHORT)
    pb = problem_for("paper-ws", horizon=N_SHORT,
                     conventions=replace(pb.scenario.conventions, path_dynamics="second-order", vs_max=0.3))
    z0, P, cold = pb.start()
    scal = Scalarization((0.6, 0.4))
    ref = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, scal, cold)
    r = make_solver("control-optimal").solve(pb.ocp, z0, P, scal, cold)
    assert np.isclose(ref.Z[1:, 7], 0.3, atol=1e-7).any()  # the bound is active
    assert np.all(r.Z[1:, 7] <= 0.3 + 1e-6)
    _agrees(pb, z0, P, scal, r, ref)


def test_closed_loop_follows_ipopt():
    pb = problem_for("paper-ws", horizon=N_SHORT)
    logs = [run_closed_loop(pb, make_solver(name), steps=3) for name in ("ipopt", "control-optimal")]
    ref, got = (log.table() for log in logs)
    assert got["success"].iloc[:-1].all()
    assert np.hypot(ref["x"] - got["x"], ref["y"] - got["y"]).max() <= 1e-4
    assert (got["stat_simulations"].iloc[:-1] > 0).all()


def test_time_limit_gives_timeout():
    pb = problem_for("paper-ws", horizon=N_SHORT)
    z0, P, cold = pb.start()
    r = make_solver("control-optimal", {"time_limit": 1e-6}).solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    assert r.status == "timeout" and not r.success
    assert r.iterations <= 1


def test_record():
    assert RECORD.requires == ("control",)
    caps = RECORD.capabilities
    assert caps.objective_bounds and caps.state_bounds and not caps.multipliers and not caps.rti
    assert RECORD.compare_steps is not None and 0 < RECORD.compare_steps <= 20
    assert set(RECORD.stats) == {"cost_evaluations", "constraint_evaluations", "simulations", "bound_violation",
                                 "passes", "slsqp_nu"}
    assert not RECORD.default and RECORD.not_default  # seconds per solve: only when named
    assert RECORD.options.has("time_limit") and not RECORD.options.has("tol")  # ftol: SLSQP's, scaled by |f|


def test_module_imports_without_control():
    code = "import sys, solvers.control_optimal; assert 'control' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cli_json_is_clean(tmp_path):
    """python-control warns and prints summaries: stdout still carries only the JSON."""
    text = (SCENARIOS / "paper-ws.toml").read_text().replace("horizon = 10", f"horizon = {N_SHORT}")
    scenario = tmp_path / "short.toml"
    scenario.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "solve", str(scenario), "--solver", "control-optimal",
                           "--json"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["solver"] == "control-optimal" and out["success"]
    assert "unable to solve optimal control problem" not in proc.stderr
