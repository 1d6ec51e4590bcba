"""``mompc compare``: the default comparison, every available backend on the paper's scenarios.

Writes, under DIR/results/ (formats in docs/formats.md):
  runs/<scenario>/<label>/   one closed loop per configuration (trajectory.csv, summary.json, ...)
  solves.csv                 the solve study (bench/studies.py)
  scaling.csv                warm closed-loop step time over the horizon N
  theorem1.jsonl             Theorem 1 cases of every converged configuration (at the reference's tol where it has one)
                             on the first WS scenario (bench/theorem1.py)
  pareto.csv                 the Pareto front of the first WS scenario by the reference backend (bench/pareto.py)
  environment.json           machine, versions, commit, date
and then the report (reports/comparison.py) into DIR.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Callable

from bench.closed_loop import run_closed_loop, write_run
from bench.environment import environment
from bench.pareto import pareto_study, write_pareto_csv
from bench.serialize import dumps, write_csv, write_json, write_text
from bench.studies import SCALING_COLUMNS, SOLVE_COLUMNS, scaling_study, solve_study
from bench.theorem1 import cross_backend
from problems.build import build_problem
from problems.scenario import load_builtin
from solvers import Configuration, configurations, reference, tight_options

DEFAULT_SCENARIOS = ("paper-ws", "paper-lo")
SAMPLE_EVERY = 20  # solve-study states: every 20th step of the reference closed loop
HORIZONS = (10, 20, 40, 80)
SCALING_STEPS = 30


def _log(message: str) -> None:
    print(f"  {message}", file=sys.stderr, flush=True)


def run_compare(out: Path, scenarios: tuple[str, ...] = DEFAULT_SCENARIOS,
                configs: list[Configuration] | None = None, horizons: tuple[int, ...] = HORIZONS,
                steps: int | None = None, theorem: bool = True, progress: Callable[[str], None] = _log) -> Path:
    """Run the comparison into ``out/results`` and return that directory."""
    configs = configs or configurations()
    results = out / "results"
    results.mkdir(parents=True, exist_ok=True)
    write_json(results / "environment.json", environment())
    solves: list[dict] = []
    scaling: list[dict] = []
    start = time.perf_counter()
    built = {}
    for name in scenarios:
        problem = built[name] = build_problem(load_builtin(name))
        logs = {}
        for i, config in enumerate(configs, 1):
            progress(f"[{time.perf_counter() - start:5.0f} s] {name}: closed loop {i}/{len(configs)} {config.label}")
            try:
                solver = config.make()
            except Exception as exc:  # noqa: BLE001 - one backend that cannot start does not end the comparison
                progress(f"{config.label}: not run ({exc})")
                continue
            log = run_closed_loop(problem, solver, steps=steps)
            summary = write_run(log, results / "runs" / name / config.label, config.record())
            logs[config.label] = log
            progress(f"{config.label}: {summary['failed_steps']} failed of {summary['steps']}, "
                     f"median {1e3 * (summary['median_solve_time_s'] or float('nan')):.2f} ms per step")
        reference_log = logs.get(reference().label) or next(iter(logs.values()), None)
        if reference_log is not None:
            samples = range(SAMPLE_EVERY, len(reference_log.rows) - 1, SAMPLE_EVERY)
            solves += solve_study(problem, reference_log, configs, samples, progress)
            write_csv(results / "solves.csv", SOLVE_COLUMNS, solves)
        if problem.scenario.formulation == "ws" and horizons:
            scaling += scaling_study(problem, configs, horizons, SCALING_STEPS, progress=progress)
            write_csv(results / "scaling.csv", SCALING_COLUMNS, scaling)
    ws = next((n for n, pb in built.items() if pb.scenario.formulation == "ws"), None)
    if ws is not None and theorem:
        problem = built[ws]
        converged = [c for c in configs if not c.closed_loop_only]
        progress(f"[{time.perf_counter() - start:5.0f} s] {ws}: Theorem 1 cases for {', '.join(c.label for c in converged)}")
        cases, _ = cross_backend(problem, converged, options={c.label: tight_options(c) for c in converged})
        write_text(results / "theorem1.jsonl", "".join(dumps(c) + "\n" for c in cases))
        progress(f"[{time.perf_counter() - start:5.0f} s] {ws}: Pareto front ({reference().label})")
        rows, _ = pareto_study(problem, reference().make())
        write_pareto_csv(rows, results / "pareto.csv")
    progress(f"[{time.perf_counter() - start:5.0f} s] comparison done")
    return results
