"""``mompc compare``: the study of the paper's scenarios, every available configuration, then the reports.

The closed loops are a study (bench/study): the same runner, store, resume and report as
``mompc study``. Into DIR:

  study/                     the study store: study.sqlite (one row per run), study.json, trajectories/,
                             scenarios/ (the runs' scenario files)
  index.html, README.md      the study report (reports/study.py): the same-answer check against the
                             reference closed loop, speed ranked among the same answers, repeats
  comparison/                the comparison report (reports/comparison) of DIR/results
  results/                   what the comparison report reads (formats in docs/formats.md):
    runs/<scenario>/<label>/   one closed loop per configuration (the repeat with the median time),
                               written from the store; run directories of configurations not in this
                               comparison are removed (a reused DIR never mixes two comparisons)
    solves.csv                 the solve study at states of the reference closed loop (bench/studies.py)
    scaling.csv                warm closed-loop step time over the horizon N
    theorem1.jsonl             Theorem 1 cases of every converged configuration on the first WS scenario
    pareto.csv                 the Pareto front of the first WS scenario by the reference backend
    environment.json           machine, versions, commit, date

Timing: every configuration's closed loop is repeated (``repeats``, default 3), the repetitions
interleaved across configurations (repeat-major order; a backend with ``compare_steps``, too slow
for the whole run, runs that many steps once and has no solve study, scaling or Theorem 1 cases), one run at a time by default
(``workers = 1``); the report gives the median over the repeats with its spread and the first
(cold) step apart. The reference closed loop (the reference configuration, IPOPT at tol 1e-10)
runs once per scenario and is the yardstick of "the same answer".

Resume: runs already in the store are not run again; solves.csv, scaling.csv, theorem1.jsonl
and pareto.csv are recomputed only when the comparison's inputs changed (results/.inputs.json).
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from bench.closed_loop import ClosedLoopLog, write_run
from bench.environment import environment
from bench.pareto import pareto_study, write_pareto_csv
from bench.serialize import dumps, write_csv, write_json, write_text
from bench.studies import SCALING_COLUMNS, SOLVE_COLUMNS, scaling_study, solve_study
from bench.study import store
from bench.study.runner import StudyOutcome, run_study
from bench.study.spec import DEFAULT_TIME_LIMIT_S, RunSpec, ScenarioPoint, StudySpec, base_table, digest, make_run
from bench.theorem1 import cross_backend
from problems.build import build_problem
from problems.scenario import load_builtin
from solvers import Configuration, backends, configurations, configurations_of, reference, tight_options

DEFAULT_SCENARIOS = ("paper-ws", "paper-lo")
SAMPLE_EVERY = 20  # solve-study states: every 20th step of the reference closed loop
HORIZONS = (10, 20, 40, 80)
SCALING_STEPS = 30
REPEATS = 3
STUDY_DIR = "study"


def _log(message: str) -> None:
    print(f"  {message}", file=sys.stderr, flush=True)


@dataclass
class CompareOutcome:
    results: Path
    study: StudyOutcome


def default_configs() -> list[Configuration]:
    """The comparison's configurations: every available default one, then the slow backends that state how
    many closed-loop steps a comparison runs (``compare_steps``), as closed loops only."""
    slow = [c for b in backends().values() if not b.default and b.compare_steps and b.availability() is None
            for c in configurations_of(b)]
    return configurations() + slow


def _steps_only(config: Configuration) -> bool:
    """A backend run for a few closed-loop steps (compare_steps): no solve study, scaling or Theorem 1 cases."""
    return bool(config.backend.compare_steps)


def compare_runs(scenarios: tuple[str, ...], configs: list[Configuration], steps: int | None,
                 repeats: int = REPEATS, time_limit_s: float = DEFAULT_TIME_LIMIT_S) -> list[RunSpec]:
    """The comparison's runs: the reference closed loop once per scenario, then every configuration
    ``repeats`` times, repeat-major (the repetitions interleave across configurations)."""
    points = []
    for name in scenarios:
        tables = base_table(name)
        tables.pop("solver", None)
        if steps is not None:
            tables.setdefault("sim", {})["duration"] = steps * float(tables.get("mpc", {}).get("dt", 0.1))
        points.append(ScenarioPoint(name, 0, tables, {}, {}))

    def steps_of(point: ScenarioPoint, config: Configuration) -> int:
        sc = load_builtin(point.family)
        slow = config.backend.compare_steps
        if steps is not None:
            return min(steps, slow) if slow else steps
        return slow or sc.steps

    ref = reference()
    has_ref = any(c.label == ref.label and c.options in ({}, dict(ref.options)) for c in configs)
    # In a comparison, the reference backend's label is the reference configuration (tight tolerance).
    runs = [] if has_ref else [make_run(p, ref.label, {}, steps_of(p, ref), time_limit_s, 0, role="reference")
                               for p in points]
    for r in range(repeats):
        for p in points:
            for c in configs:
                if r and _steps_only(c):
                    continue  # seconds per step: timed once, not repeated
                role = "reference" if c.label == ref.label else "study"
                runs.append(make_run(p, c.label, {}, steps_of(p, c), time_limit_s, r, role=role))
    return runs


def _median_repeat(rows: list[dict]) -> dict:
    timed = sorted(rows, key=lambda r: (r["median_solve_ms"] is None, r["median_solve_ms"] or 0.0, r["repeat"]))
    return timed[(len(timed) - 1) // 2] if all(r["median_solve_ms"] is not None for r in timed) else timed[0]


def _log_of(folder: Path, row: dict, problem) -> ClosedLoopLog | None:
    """A closed loop read back from the store (its trajectory file), as the runner logged it."""
    import math

    if not row.get("trajectory"):
        return None
    df = store.read_trajectory(folder, row["trajectory"])
    records = []
    for rec in df.to_dict("records"):
        out = {}
        for k, v in rec.items():
            if isinstance(v, float) and math.isnan(v):
                continue
            if k == "success":
                v = v is True or str(v) == "True"
            out[k] = v
        records.append(out)
    return ClosedLoopLog(problem, row["backend"], records)


def _write_run_dirs(results: Path, folder: Path, rows: list[dict], problems: dict) -> None:
    """results/runs/<scenario>/<label>/ from the store; other run directories there are removed."""
    import json

    keep = set()
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:  # every configuration, the reference's included
        groups.setdefault((r["family"], r["solver"]), []).append(r)
    for (scenario, label), rs in groups.items():
        row = _median_repeat(rs)
        log = _log_of(folder, row, problems[scenario])
        if log is None or len(log.rows) < 2:
            continue
        target = results / "runs" / scenario / label
        write_run(log, target, json.loads(row["record"]))
        keep.add(target)
    runs_dir = results / "runs"
    if runs_dir.is_dir():
        for scen in runs_dir.iterdir():
            if not scen.is_dir():
                continue
            for d in scen.iterdir():
                if d.is_dir() and d not in keep and (d / "run.json").exists():
                    shutil.rmtree(d)  # a run of another comparison in this DIR
            if not any(scen.iterdir()):
                scen.rmdir()


def compare(out: Path, scenarios: tuple[str, ...] = DEFAULT_SCENARIOS, configs: list[Configuration] | None = None,
            horizons: tuple[int, ...] = HORIZONS, steps: int | None = None, theorem: bool = True,
            progress: Callable[[str], None] = _log, repeats: int = REPEATS, workers: int | None = 1,
            dask: str | None = None, fresh: bool = False, show_progress: bool = True) -> CompareOutcome:
    """Run the comparison into ``out`` (the study in out/study, the result files in out/results)."""
    configs = configs or default_configs()
    results = out / "results"
    results.mkdir(parents=True, exist_ok=True)
    folder = out / STUDY_DIR
    write_json(results / "environment.json", environment())
    start = time.perf_counter()
    runs = compare_runs(scenarios, configs, steps, repeats)
    spec = StudySpec(name="compare", base={}, base_name=",".join(scenarios), solvers=[c.label for c in configs],
                     steps=steps, time_limit_s=DEFAULT_TIME_LIMIT_S, repeats=repeats, seed=0, options={}, families=[],
                     source={"compare": {"scenarios": list(scenarios), "solvers": [c.label for c in configs],
                                         "steps": steps, "repeats": repeats}})
    progress(f"closed loops: {len(runs)} runs ({len(configs)} configurations × {len(scenarios)} scenarios, "
             f"{repeats} repeats (1 for the slow ones), and the reference closed loop of each scenario)")
    outcome = run_study(spec, folder, workers=workers, dask=dask, fresh=fresh, extra_runs=runs,
                        progress=show_progress)
    problems = {name: build_problem(load_builtin(name)) for name in scenarios}
    _write_run_dirs(results, folder, outcome.rows, problems)

    inputs_file = results / ".inputs.json"
    key = digest({"scenarios": scenarios, "configs": [[c.label, dict(c.options)] for c in configs],
                  "steps": steps, "horizons": list(horizons), "theorem": theorem,
                  "runs": sorted(r["run_key"] for r in outcome.rows)})
    previous = inputs_file.read_text(encoding="utf-8").strip() if inputs_file.is_file() else ""
    have = all((results / f).is_file() for f in ("solves.csv",)) and (
        not horizons or (results / "scaling.csv").is_file())
    if previous == key and have and not fresh:
        progress("solve study, scaling, Theorem 1 and Pareto front: unchanged inputs, kept")
    else:
        inputs_file.unlink(missing_ok=True)
        for name in ("solves.csv", "scaling.csv", "theorem1.jsonl", "pareto.csv"):
            (results / name).unlink(missing_ok=True)
        _extras(results, folder, outcome, configs, problems, scenarios, horizons, theorem, progress, start)
        write_text(inputs_file, key + "\n")
    progress(f"[{time.perf_counter() - start:5.0f} s] comparison done")
    return CompareOutcome(results, outcome)


def _extras(results: Path, folder: Path, outcome: StudyOutcome, configs, problems, scenarios, horizons, theorem,
            progress, start) -> None:
    skipped = [c.label for c in configs if _steps_only(c)]
    if skipped:
        progress(f"{', '.join(skipped)}: closed loops only (seconds per solve), no solve study, scaling or Theorem 1")
    configs = [c for c in configs if not _steps_only(c)]
    solves: list[dict] = []
    scaling: list[dict] = []
    for name in scenarios:
        problem = problems[name]
        ref_row = next((r for r in outcome.rows if r["family"] == name and r["role"] == "reference"), None)
        reference_log = _log_of(folder, ref_row, problem) if ref_row else None
        if reference_log is not None:
            samples = range(SAMPLE_EVERY, len(reference_log.rows) - 1, SAMPLE_EVERY)
            progress(f"[{time.perf_counter() - start:5.0f} s] {name}: solve study at {len(samples)} states")
            solves += solve_study(problem, reference_log, configs, samples, progress)
            write_csv(results / "solves.csv", SOLVE_COLUMNS, solves)
        if problem.scenario.formulation == "ws" and horizons:
            scaling += scaling_study(problem, configs, horizons, SCALING_STEPS, progress=progress)
            write_csv(results / "scaling.csv", SCALING_COLUMNS, scaling)
    if not (results / "solves.csv").is_file():
        write_csv(results / "solves.csv", SOLVE_COLUMNS, [])
    ws = next((n for n, pb in problems.items() if pb.scenario.formulation == "ws"), None)
    if ws is not None and theorem:
        problem = problems[ws]
        converged = [c for c in configs if not c.closed_loop_only]
        progress(f"[{time.perf_counter() - start:5.0f} s] {ws}: Theorem 1 cases for {', '.join(c.label for c in converged)}")
        cases, _ = cross_backend(problem, converged, options={c.label: tight_options(c) for c in converged})
        write_text(results / "theorem1.jsonl", "".join(dumps(c) + "\n" for c in cases))
        progress(f"[{time.perf_counter() - start:5.0f} s] {ws}: Pareto front ({reference().label})")
        rows, _ = pareto_study(problem, reference().make())
        write_pareto_csv(rows, results / "pareto.csv")


def run_compare(out: Path, scenarios: tuple[str, ...] = DEFAULT_SCENARIOS,
                configs: list[Configuration] | None = None, horizons: tuple[int, ...] = HORIZONS,
                steps: int | None = None, theorem: bool = True, progress: Callable[[str], None] = _log,
                **kw) -> Path:
    """Run the comparison into ``out`` and return ``out/results`` (the files the comparison report reads)."""
    return compare(out, scenarios, configs, horizons, steps, theorem, progress, **kw).results
