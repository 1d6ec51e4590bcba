"""Benchmarks (``pytest bench --benchmark-only``): time per closed-loop step of each backend.

Performance targets are read off these numbers (medians in one run), never asserted by
a timed test. The closed-loop benchmark stores the per-step solve-time distribution
(median, p95, max, iterations) in ``extra_info``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from bench.controller import MOMPCController
from problems.mompc import build_problem
from problems.scenario import load_scenario
from solvers import available_solvers, make_solver

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def _problem(name: str, horizon: int = 10):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    return build_problem(scenario.with_(horizon=horizon))


@pytest.mark.parametrize("solver_name", available_solvers())
@pytest.mark.parametrize("scenario", ["paper-ws", "paper-lo"])
def test_closed_loop(benchmark, solver_name, scenario):
    """The paper's scenario, 200 steps at N = 10: per-step solve times."""
    pb = _problem(scenario)
    log = benchmark.pedantic(lambda: run_closed_loop(pb, make_solver(solver_name)), rounds=1, iterations=1)
    times = log.column("solve_time_s")[:-1]
    its = log.column("iterations")[:-1]
    benchmark.extra_info.update({
        "median_step_s": float(np.median(times)), "p95_step_s": float(np.percentile(times, 95)),
        "max_step_s": float(np.max(times)), "median_iterations": float(np.median(its)),
        "failed_steps": int(sum(not r["success"] for r in log.rows[:-1])),
    })


@pytest.mark.parametrize("solver_name", available_solvers())
@pytest.mark.parametrize("horizon", [10, 20, 40, 80])
def test_warm_ws_step(benchmark, solver_name, horizon):
    """One warm-started WS solve at t = 2 s of the paper's run: the hot path of Algorithm 1."""
    pb = _problem("paper-ws", horizon)
    log = run_closed_loop(pb, make_solver(solver_name), steps=20)
    row = log.rows[-1]
    xi = np.array([row[k] for k in ("x", "y", "psi", "u", "v", "r", "s")])
    controller = MOMPCController(pb, make_solver(solver_name))
    vs_prev = log.rows[-2]["vs"]
    controller.decide(xi, vs_prev, xi[6])  # sets the warm start
    plan = controller._plan

    def step():
        controller._plan = plan
        return controller.decide(xi, vs_prev, xi[6])

    d = benchmark(step)
    assert d.success
    benchmark.extra_info["iterations"] = d.iterations
