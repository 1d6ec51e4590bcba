"""Running a study: expand the spec, skip what the store has, run the rest on an engine, commit each run.

:func:`run_study` is the one code path of ``mompc study`` and ``mompc compare``. Order of work:

1. the spec's scenarios are written to DIR/scenarios/ (scenario files ``mompc simulate`` accepts);
2. DIR/study.json names the study's run keys (a reused DIR with another spec keeps its old rows,
   but the report reads the runs of the last spec only);
3. the runs whose key is not in DIR/study.sqlite go to the engine, in the spec's order (repeat-major,
   so timed repetitions interleave across solvers); each finished run's trajectory file is written,
   then its row is committed: a killed study loses only the runs in flight.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.serialize import write_text
from bench.study import store
from bench.study.engines import InProcess, make_engine
from bench.study.spec import RunSpec, ScenarioPoint, StudySpec, scenario_text


@dataclass
class StudyOutcome:
    """What a study run did: its runs, how many ran now, the rows of the study's runs."""

    folder: Path
    runs: list[RunSpec]
    ran: int
    skipped: int
    rows: list[dict] = field(default_factory=list)
    wall_s: float = 0.0
    engine: str = ""
    workers: int = 1

    def statuses(self) -> dict[str, dict[str, int]]:
        """Per solver label: status -> runs."""
        out: dict[str, dict[str, int]] = {}
        for r in self.rows:
            per = out.setdefault(r["solver"], {})
            per[r["status"]] = per.get(r["status"], 0) + 1
        return out

    def failed_steps(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in self.rows:
            out[r["solver"]] = out.get(r["solver"], 0) + int(r["failed_steps"] or 0)
        return out

    @property
    def complete(self) -> bool:
        """Every run of the study has its row."""
        return len(self.rows) == len(self.runs)

    @property
    def any_failure(self) -> bool:
        return any(r["status"] != "ok" or (r["failed_steps"] or 0) > 0 for r in self.rows)

    def summary_lines(self) -> list[str]:
        lines = [f"study {self.folder}: {len(self.rows)} of {len(self.runs)} runs recorded "
                 f"({self.ran} run now, {self.skipped} already in the store), {self.wall_s:.1f} s, "
                 f"engine {self.engine} with {self.workers} worker(s)"]
        steps = self.failed_steps()
        for label, counts in self.statuses().items():
            words = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
            lines.append(f"  {label}: {words}; {steps.get(label, 0)} failed steps")
        return lines


def scenario_file(point: ScenarioPoint, label: str | None = None, options: dict | None = None) -> str:
    stem = f"{point.family}-{point.scenario_id}"
    return f"scenarios/{stem}--{label}.toml" if options else f"scenarios/{stem}.toml"


def _write_scenarios(folder: Path, runs: list[RunSpec]) -> None:
    (folder / "scenarios").mkdir(exist_ok=True)
    written = set()
    for run in runs:
        rel = scenario_file(run.point, run.label, run.options)
        if rel in written:
            continue
        written.add(rel)
        text = scenario_text(run.point, run.label, run.options)
        target = folder / rel
        if not target.is_file() or target.read_text(encoding="utf-8") != text:
            write_text(target, text)


def _row(spec_name: str, run: RunSpec, result: dict, traj: str | None, env_id: str, engine: str,
         workers: int, backend: str) -> dict[str, Any]:
    from bench.serialize import jsonable

    sc = run.point.scenario
    mpc = sc.get("mpc", {})
    row = {k: v for k, v in result.items() if k in store.NAMES}
    row.update({
        "run_key": run.run_key, "study": spec_name, "family": run.family, "scenario_id": run.point.scenario_id,
        "scenario_file": scenario_file(run.point, run.label, run.options),
        # The scenario file carries the [plant] table too: `mompc simulate` of it reproduces every run.
        "reproducible": 1, "plant": run.point.plant or None,
        "axis_values": jsonable(run.point.values), "role": run.role, "solver": run.label,
        "backend": backend,
        "options": run.resolved_options, "repeat": run.repeat,
        "formulation": mpc.get("formulation", "ws"), "horizon": int(mpc.get("horizon", 10)),
        "dt": float(mpc.get("dt", 0.1)), "path_type": sc.get("path", {}).get("type"),
        "u_ref": float(mpc.get("u_ref", 1.0)), "steps_planned": run.steps,
        "trajectory": traj, "workers": workers, "engine": engine, "environment": env_id,
        "started_at": store.iso(result.get("started_at")), "finished_at": store.iso(result.get("finished_at")),
        "summary": jsonable(result.get("summary")), "run_meta": jsonable(result.get("meta")),
        "record": jsonable(result.get("record")),
    })
    if row.get("steps") is None:
        row["steps"] = 0
    if row.get("failed_steps") is None:
        row["failed_steps"] = 0
    return row


def _progress_bar(total: int, name: str):
    try:
        import tqdm

        tqdm.tqdm.monitor_interval = 0  # no monitor thread: workers are forked later
        tty = sys.stderr.isatty()
        return tqdm.tqdm(total=total, desc=name, unit="run", file=sys.stderr, dynamic_ncols=True,
                         mininterval=0.5 if tty else 10.0, smoothing=0.1)
    except ImportError:  # pragma: no cover - declared dependency
        return None


def run_study(spec: StudySpec, folder: str | Path, *, workers: int | None = None, dask: str | None = None,
              fresh: bool = False, extra_runs: list[RunSpec] | None = None, progress: bool = True,
              engine=None) -> StudyOutcome:
    """Run the study into ``folder`` (created); return what it did. Raises only on bad input."""
    from bench.environment import environment
    from solvers import configuration

    started = time.perf_counter()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if fresh:
        store.clear(folder)
    for sub in ("trajectories", "scenarios"):  # what a killed study left half-written (never renamed into place)
        if (folder / sub).is_dir():
            for tmp in (folder / sub).glob(".*.tmp"):
                tmp.unlink(missing_ok=True)
    runs = spec.runs() + list(extra_runs or [])
    by_key = {r.run_key: r for r in runs}
    _write_scenarios(folder, runs)
    db = store.connect(folder)
    try:
        done = store.finished(db)
        todo = [r for r in runs if r.run_key not in done]
        env = {**environment(), "load_avg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
        env_id = store.put_environment(db, env)
        engine = engine or (make_engine(workers, dask) if todo else InProcess())
        store.write_manifest(folder, {
            "study": spec.name, "spec": spec.source, "base": spec.base_name, "solvers": spec.solvers,
            "repeats": spec.repeats, "steps": spec.steps, "time_limit_s": spec.time_limit_s, "seed": spec.seed,
            "families": [f["name"] for f in spec.families], "run_keys": list(by_key),
            "trajectory_format": store.TRAJECTORY_FORMAT, "engine": engine.name, "workers": engine.workers,
            "environment": env_id,
        })
        backend_of = {label: configuration(label).backend.name for label in {r.label for r in runs}}
        tasks = []
        for r in todo:
            backend = configuration(r.label).backend
            tasks.append({**r.task(), "backend": backend.name, "conflicts": tuple(backend.process_conflicts)})
        bar = _progress_bar(len(todo), spec.name) if progress and todo else None
        failures = 0
        columns_cache: dict = {}

        def on_result(result: dict) -> None:
            nonlocal failures
            run = by_key[result["run_key"]]
            traj = None
            if result.get("rows"):
                from bench.closed_loop import TRAJECTORY_COLUMNS

                extra = tuple(sorted({k for row in result["rows"] for k in row if k.startswith(("stat_", "ctrl_"))}))
                columns = columns_cache.setdefault(extra, TRAJECTORY_COLUMNS + extra)
                traj = store.write_trajectory(folder, run.run_key, result["rows"], columns)
            store.insert(db, _row(spec.name, run, result, traj, env_id, engine.name, engine.workers,
                                  backend_of[run.label]))
            if result["status"] != "ok":
                failures += 1
            if bar is not None:
                bar.set_postfix_str(f"failures={failures}", refresh=False)
                bar.update(1)

        try:
            if tasks:
                engine.run(tasks, on_result)
        finally:
            engine.close()
            if bar is not None:
                bar.close()
        rows = store.rows(db, by_key)
    finally:
        db.close()
    order = {k: i for i, k in enumerate(by_key)}
    rows.sort(key=lambda r: order[r["run_key"]])
    return StudyOutcome(folder, runs, len(todo), len(runs) - len(todo), rows, time.perf_counter() - started,
                        engine.name, engine.workers)
