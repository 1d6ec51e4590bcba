"""Benchmarks: ``pytest bench --benchmark-only`` (kept out of the default test run).

Every available default backend configuration (solvers.configurations()) on the paper's WS and LO
scenarios, at the state of step 20 of the reference closed loop:

* ``cold solve`` / ``warm solve``: one OCP solve (WS (14), or LO stage 2 (18b) with the
  reference's δ) from the nominal start, or from the reference's previous solution shifted;
* ``closed-loop step``: one sampling instant of Algorithm 1 or 2 from the previous plan, after
  ten steps of the backend's own along the reference's states;
* ``closed loop``: the whole 200-step run, once, with the per-step distribution in extra_info;
* ``scaling N=…``: the WS closed-loop step at N = 10, 20, 40, 80.

Groups hold the same work for every backend, so ``--benchmark-group-by=group`` compares
backends; save with ``--benchmark-autosave`` and compare runs with
``pytest-benchmark compare``. Each benchmark asserts that the solve succeeded and that its
objective agrees with the reference (solvers.reference(): IPOPT at tol 1e-10) within the
tolerance its backend record states, so a fast wrong answer fails instead of looking good. Targets are
read off these numbers (medians in one run), never asserted as timings.
"""

from __future__ import annotations

import time
from functools import lru_cache

import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from bench.controller import MOMPCController
from bench.studies import problems_at
from problems.build import build_problem
from problems.scenario import load_builtin
from solvers import Configuration, configurations, reference

CONFIGS = configurations()
SINGLE = [c for c in CONFIGS if not c.closed_loop_only]
STEP = 20  # the benchmarked state: t = 2 s of the paper's run
WARMUP = 10  # closed-loop steps the controller takes before it (from the reference's states)
# One real-time iteration (a single QP from the shifted plan) is not a converged solve, and its
# iterate is not dynamically feasible, so its objective says little: its applied input ω_0 is
# checked against the reference's, to this fraction of each input's range.
RTI_INPUT_AGREEMENT = 0.05
# A configuration whose warm step takes longer than this (ten sampling periods) is reported
# as skipped with its measured time instead of being timed over many rounds.
STEP_BUDGET_S = 1.0


BY_LABEL = {c.label: c for c in CONFIGS}


def _labels(configs: list[Configuration]) -> list[str]:
    """Parameters are the labels (plain strings, so the saved JSON names the configuration)."""
    return [c.label for c in configs]


@lru_cache(maxsize=None)
def _problem(scenario: str, horizon: int = 10):
    return build_problem(load_builtin(scenario).with_(horizon=horizon))


@lru_cache(maxsize=None)
def _reference_log(scenario: str, horizon: int = 10):
    return run_closed_loop(_problem(scenario, horizon), reference().make(), steps=STEP + 1)


@lru_cache(maxsize=None)
def _case(scenario: str, horizon: int = 10):
    """The last problem of step STEP (WS, or LO stage 2), with the reference's solution."""
    return problems_at(_problem(scenario, horizon), _reference_log(scenario, horizon), STEP, reference().make())[-1]


def _record(config: Configuration) -> dict:
    """What a report needs to know of the configuration (the reference, the agreement tolerance)."""
    return {"reference": config.label == reference().label, "agreement_tol": config.agreement_tol}


def _gap(objective: float, ref: float) -> float:
    return abs(objective - ref) / max(1.0, abs(ref))


def _agreement(config: Configuration, ocp, r, ref) -> tuple[float, float]:
    """(gap, tolerance): the objective gap of a converged solve; for one real-time iteration
    the largest deviation of ω_0 from the reference's, relative to the input ranges."""
    if config.closed_loop_only:
        return float(np.max(np.abs(r.U[0] - ref.U[0]) / (ocp.ubu - ocp.lbu))), RTI_INPUT_AGREEMENT
    return _gap(r.objective, ref.objective), config.agreement_tol


@pytest.mark.parametrize("config", _labels(SINGLE))
@pytest.mark.parametrize("start", ["cold", "warm"])
@pytest.mark.parametrize("scenario", ["paper-ws", "paper-lo"])
def test_solve(benchmark, scenario, start, config):
    config = BY_LABEL[config]
    pb, case = _problem(scenario), _case(scenario)
    benchmark.group = f"{start} solve: {scenario} ({case.case})"
    guess = pb.cold_start(case.z0, case.P) if start == "cold" else case.warm
    solver = config.make()
    r = benchmark(solver.solve, pb.ocp, case.z0, case.P, case.scal, guess)
    benchmark.extra_info.update(iterations=r.iterations, status=r.status, **_record(config),
                                objective_gap=_gap(r.objective, case.ref.objective))
    assert r.success, r.status
    assert _gap(r.objective, case.ref.objective) <= config.agreement_tol


def _step_benchmark(benchmark, config: Configuration, scenario: str, horizon: int) -> None:
    pb, log = _problem(scenario, horizon), _reference_log(scenario, horizon)
    xi, vs_prev = log.state(STEP)
    controller = MOMPCController(pb, config.make())
    # The previous plan: the backend's own decisions along the reference's states of the
    # WARMUP steps before (a real-time iteration contracts over steps, not within one).
    for j in range(STEP - WARMUP, STEP):
        controller.decide(*log.state(j), log.rows[j]["s"])
    before = controller.state()

    def step():
        controller.restore(before)
        return controller.decide(xi, vs_prev, xi[6])

    started = time.perf_counter()
    step()
    once = time.perf_counter() - started
    if once > STEP_BUDGET_S:
        pytest.skip(f"{config.label}: one warm step at N = {horizon} took {once:.1f} s (> {STEP_BUDGET_S:g} s): not timed")
    d = benchmark(step)
    ref = _case(scenario, horizon).ref
    gap, tolerance = _agreement(config, pb.ocp, d.result, ref)
    benchmark.extra_info.update(iterations=d.iterations, status=d.status, gap=gap, gap_tolerance=tolerance,
                                **_record(config))
    assert d.success, d.status
    assert gap <= tolerance


@pytest.mark.parametrize("config", _labels(CONFIGS))
@pytest.mark.parametrize("scenario", ["paper-ws", "paper-lo"])
def test_closed_loop_step(benchmark, scenario, config):
    config = BY_LABEL[config]
    benchmark.group = f"closed-loop step: {scenario}"
    _step_benchmark(benchmark, config, scenario, 10)


@pytest.mark.parametrize("config", _labels(CONFIGS))
@pytest.mark.parametrize("horizon", [10, 20, 40, 80])
def test_scaling(benchmark, horizon, config):
    config = BY_LABEL[config]
    benchmark.group = f"scaling: paper-ws closed-loop step, N = {horizon}"
    _step_benchmark(benchmark, config, "paper-ws", horizon)


@lru_cache(maxsize=None)
def _reference_run(scenario: str):
    return run_closed_loop(_problem(scenario), reference().make())


# RMS distance of the closed-loop (x, y) trajectory to the reference's that counts as tracking it.
TRACKING_RMS_M = 1e-2


@pytest.mark.parametrize("config", _labels(CONFIGS))
@pytest.mark.parametrize("scenario", ["paper-ws", "paper-lo"])
def test_closed_loop(benchmark, scenario, config):
    """The paper's scenario, 200 steps at N = 10, once: the per-step distribution."""
    config = BY_LABEL[config]
    benchmark.group = f"closed loop: {scenario}, 200 steps"
    pb = _problem(scenario)
    log = benchmark.pedantic(lambda: run_closed_loop(pb, config.make()), rounds=1, iterations=1)
    times = log.column("solve_time_s")[:-1]
    its = log.column("iterations")[:-1]
    ref = _reference_run(scenario)
    n = min(len(log.rows), len(ref.rows))
    xy = np.column_stack([log.column("x")[:n] - ref.column("x")[:n], log.column("y")[:n] - ref.column("y")[:n]])
    rms = float(np.sqrt(np.mean(np.sum(xy ** 2, axis=1))))
    failed = int(sum(not r["success"] for r in log.rows[:-1]))
    benchmark.extra_info.update({
        "median_step_s": float(np.median(times)), "p95_step_s": float(np.percentile(times, 95)),
        "max_step_s": float(np.max(times)), "median_iterations": float(np.median(its)),
        "failed_steps": failed, "xy_rms_vs_reference_m": rms, **_record(config),
    })
    assert failed == 0
    assert rms <= TRACKING_RMS_M
