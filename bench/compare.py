"""``mompc compare``: the default comparison, every available backend on the paper's scenarios.

Writes, under DIR/results/ (formats in docs/formats.md):
  runs/<scenario>/<label>/   one closed loop per configuration (trajectory.csv, summary.json, ...)
  solves.csv                 the solve study (bench/studies.py)
  scaling.csv                warm closed-loop step time over the horizon N
  theorem1.jsonl             Theorem 1 cases of every backend (at tol 1e-10 where it has a tol option)
                             on the first WS scenario (bench/theorem1.py)
  pareto.csv                 the Pareto front of the first WS scenario by IPOPT (bench/pareto.py)
  environment.json           machine, versions, commit, date
and then the report (reports/comparison.py) into DIR.
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path
from typing import Callable

from bench.backends import Configuration, configurations, reference, tight_options
from bench.closed_loop import run_closed_loop, write_run
from bench.environment import environment
from bench.pareto import pareto_study, write_pareto_csv
from bench.serialize import dumps, write_json
from bench.studies import SCALING_COLUMNS, SOLVE_COLUMNS, scaling_study, solve_study
from bench.theorem1 import cross_backend
from problems.mompc import build_problem
from problems.scenario import load_scenario

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
DEFAULT_SCENARIOS = ("paper-ws", "paper-lo")
SAMPLE_EVERY = 20  # solve-study states: every 20th step of the reference closed loop
HORIZONS = (10, 20, 40, 80)
SCALING_STEPS = 30


def _log(message: str) -> None:
    print(f"  {message}", file=sys.stderr, flush=True)


def write_rows(path: Path, columns: tuple[str, ...], rows: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if row.get(k) is None else row.get(k) for k in columns})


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
        problem = built[name] = build_problem(load_scenario(SCENARIO_DIR / f"{name}.toml"))
        logs = {}
        for i, config in enumerate(configs, 1):
            progress(f"[{time.perf_counter() - start:5.0f} s] {name}: closed loop {i}/{len(configs)} {config.label}")
            try:
                solver = config.make()
            except Exception as exc:  # noqa: BLE001 - one backend that cannot start does not end the comparison
                progress(f"{config.label}: not run ({exc})")
                continue
            log = run_closed_loop(problem, solver, steps=steps)
            summary = write_run(log, results / "runs" / name / config.label, label=config.label,
                                extra={"backend": config.solver, "solver_options": config.options})
            logs[config.label] = log
            progress(f"{config.label}: {summary['failed_steps']} failed of {summary['steps']}, "
                     f"median {1e3 * (summary['median_solve_time_s'] or float('nan')):.2f} ms per step")
        reference_log = logs.get("ipopt") or next(iter(logs.values()), None)
        if reference_log is not None:
            samples = range(SAMPLE_EVERY, len(reference_log.rows) - 1, SAMPLE_EVERY)
            solves += solve_study(problem, reference_log, configs, samples, progress)
            write_rows(results / "solves.csv", SOLVE_COLUMNS, solves)
        if problem.scenario.formulation == "ws" and horizons:
            scaling += scaling_study(problem, configs, horizons, SCALING_STEPS, progress=progress)
            write_rows(results / "scaling.csv", SCALING_COLUMNS, scaling)
    ws = next((n for n, pb in built.items() if pb.scenario.formulation == "ws"), None)
    if ws is not None and theorem:
        problem = built[ws]
        names = list(dict.fromkeys(c.solver for c in configs))
        progress(f"[{time.perf_counter() - start:5.0f} s] {ws}: Theorem 1 cases for {', '.join(names)}")
        cases, _ = cross_backend(problem, names, options={n: tight_options(n) for n in names})
        (results / "theorem1.jsonl").write_text("".join(dumps(c) + "\n" for c in cases))
        progress(f"[{time.perf_counter() - start:5.0f} s] {ws}: Pareto front (ipopt)")
        rows, _ = pareto_study(problem, reference())
        write_pareto_csv(rows, results / "pareto.csv")
    progress(f"[{time.perf_counter() - start:5.0f} s] comparison done")
    return results
