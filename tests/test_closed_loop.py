"""Closed loops on every path type and both presets, the speed-reference modes, the claims' metrics, reproduce."""

import json
from dataclasses import replace

import numpy as np
import pytest

from bench.metrics import monotonicity, settling_time, trapezoid
from bench.cli import main
from bench.closed_loop import ClosedLoopLog, run_closed_loop
from problems.build import build_problem
from problems.scenario import parse_scenario
from solvers import make_solver

PATHS = {
    "sinusoid": ({"type": "sinusoid"}, [0.5, 0, 0, 0, 0, 0]),
    "line": ({"type": "line", "heading": 0.5}, [0, -0.5, 0, 0, 0, 0]),
    "circle": ({"type": "circle", "radius": 3.0}, [0, -2.5, 0, 0, 0, 0]),
    "figure8": ({"type": "figure8", "size": 4.0}, [0.3, -0.3, 0, 0, 0, 0]),
    "waypoints": ({"type": "waypoints", "points": [[0, 0], [3, 1], [6, -1], [9, 1]]}, [0, -0.5, 0, 0, 0, 0]),
}


def _scenario(path, state, **mpc):
    return parse_scenario({"path": path, "initial": {"state": state}, "mpc": mpc, "sim": {"duration": 3.0}})


@pytest.mark.parametrize("conventions", ["paper", "authors"])
@pytest.mark.parametrize("formulation", ["ws", "lo"])
@pytest.mark.parametrize("kind", sorted(PATHS))
def test_every_path_and_preset_runs_and_approaches_the_path(kind, formulation, conventions):
    path, state = PATHS[kind]
    pb = build_problem(_scenario(path, state, formulation=formulation, conventions=conventions))
    log = run_closed_loop(pb, make_solver("ipopt"))
    assert all(r["success"] for r in log.rows[:-1]), [r["status"] for r in log.rows if not r.get("success", True)]
    err = [pb.path_error(np.array([r[k] for k in ("x", "y", "psi", "u", "v", "r", "s")])) for r in log.rows]
    assert err[-1] < 0.05 and err[-1] < err[0]


def test_second_order_path_dynamics_closed_loop():
    """(39): the loop converges and ṡ, now a state, respects the forward-motion bound."""
    path, state = PATHS["sinusoid"]
    pb = build_problem(_scenario(path, state, path_dynamics="second-order"))
    log = run_closed_loop(pb, make_solver("ipopt"))
    assert all(r["success"] for r in log.rows[:-1])
    sdot = log.column("sdot")
    assert np.all(sdot >= 0.0) and sdot[-1] > 0.1
    np.testing.assert_allclose(np.diff(sdot), 0.1 * log.column("vs")[:-1], atol=1e-12)
    assert pb.path_error(np.array([log.rows[-1][k] for k in ("x", "y", "psi", "u", "v", "r", "s", "sdot")])) < 0.05


class _RecordingSolver:
    """Records the speed reference each solve is given, then fails (the loop must go on)."""

    name = "recording"

    def __init__(self):
        self.s_r0 = []

    def solve(self, ocp, x0, P, scal, guess):
        self.s_r0.append(P[0, 0])
        raise RuntimeError("recording only")


@pytest.mark.parametrize("mode", ["restart", "clock"])
def test_speed_reference_modes(mode):
    path, state = PATHS["sinusoid"]
    # v_s ≤ 0.5 < ṡ_r: the fallback input moves s slower than the clock runs.
    scenario = _scenario(path, state, speed_reference=mode)
    pb = build_problem(scenario.with_(conventions=replace(scenario.conventions, vs_max=0.5)))
    solver = _RecordingSolver()
    log = run_closed_loop(pb, solver, steps=6)
    assert all(r["status"] == "error: RuntimeError: recording only" for r in log.rows[:-1])
    s = log.column("s")[:-1]
    clock = [0.0]
    for _ in range(5):
        clock.append(pb.advance_clock(clock[-1]))
    expected = s if mode == "restart" else np.array(clock)
    np.testing.assert_allclose(solver.s_r0, expected, rtol=1e-12, atol=1e-12)
    assert not np.allclose(s, clock)


def _fake_log(errors):
    pb = build_problem(_scenario({"type": "line"}, [0, 0, 0, 0, 0, 0]))
    rows = [{"t": 0.1 * k, "x": 0.1 * k, "y": e, "psi": 0, "u": 1, "v": 0, "r": 0, "s": 0.1 * k}
            for k, e in enumerate(errors)]
    return ClosedLoopLog(pb, "fake", rows)


def test_convergence_metrics_on_known_errors():
    log = _fake_log([0.5, 0.2, 0.04, 0.06, 0.01, 0.0])
    assert settling_time(log.column("t"), log.path_errors(), 0.05) == pytest.approx(0.4)
    short = _fake_log([0.5, 0.1, 0.06])
    assert settling_time(short.column("t"), short.path_errors(), 0.05) is None
    assert trapezoid(log.column("t"), log.path_errors()) == pytest.approx(0.1 * (0.35 + 0.12 + 0.05 + 0.035 + 0.005))
    rising = monotonicity(np.array([5.0, 4.0, 4.5, 1.0, 1.0]))
    assert (rising.violations, rising.largest_relative_increase) == (1, pytest.approx(0.125))
    assert monotonicity(np.array([3.0, 2.0, 1.0])).violations == 0


def test_reproduce_writes_claims_figures_and_report(tmp_path):
    out = tmp_path / "repro"
    assert main(["reproduce", "--out", str(out), "--duration", "2"]) == 0
    claims = (out / "claims.csv").read_text().splitlines()
    assert len(claims) == 1 + 40  # the claims under paper, authors, authors with the full feed-forward, Section V
    assert claims[0] == "solver,claim,conventions,variant,measured,criterion,holds"
    report = (out / "REPRODUCTION.md").read_text()
    assert report.count("![") == 20  # Figs. 1-7 under each preset, Figs. 4-7 of the Section V LO, solve times, Pareto
    for line in report.splitlines():
        if line.startswith("!["):
            assert (out / line.split("](")[1].rstrip(")")).stat().st_size > 5000
    for run in ("ws-paper-beta0.1", "ws-authors-beta10", "lo-paper", "lo-authors-eps100"):
        summary = json.loads((out / "runs" / run / "summary.json").read_text())
        assert summary["steps"] == 20


def test_a_steps_times_in_its_stats_are_summed_over_its_stages():
    """LO solves two stages per step: the logged times (stat keys ending in _s) add both, as solve_time_s does,
    so that a step's QP-solver time compares with its solve time; the other stats are the last stage's."""
    from bench.controller import MOMPCController
    from problems.scenario import load_builtin

    pb = build_problem(load_builtin("paper-lo"))
    xi = pb.initial_xi()
    d = MOMPCController(pb, make_solver("sqp-piqp")).decide(xi, 0.0, xi[6])
    assert [s["stage"] for s in d.stages] == ["lo1", "lo2"] and d.success
    first, last = (s["stats"] for s in d.stages)
    for key in ("qp_solver_s", "qp_s", "eval_s"):
        assert d.stats[key] == pytest.approx(first[key] + last[key], rel=1e-12) and first[key] > 0 and last[key] > 0
    assert d.stats["kkt"] == last["kkt"]
    assert 0 < d.stats["qp_solver_s"] < d.solve_time_s
