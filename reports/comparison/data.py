"""Loading the result files of a comparison (formats in docs/formats.md and docs/validation.md).

Any mix of files and directories, directories searched recursively: closed-loop run
directories (run.json, trajectory.csv, summary.json, path.csv), ``solves.csv``,
``scaling.csv``, ``environment.json``, pytest-benchmark JSON files, ``theorem1*.jsonl`` and
``pareto.csv``. Every file goes through :mod:`reports.read`; a missing path or a malformed
file raises :class:`reports.read.ResultFileError` (a ValueError).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import pandas as pd

from reports.read import (
    BENCHMARK, ENVIRONMENT, MANIFEST_FILE, PARETO, RUN_FILES, SCALING, SOLVES, THEOREM1, ResultFileError, check_object,
    read_json, read_jsonl, read_table,
)
from reports.runs import Run, load_run


@dataclass
class Results:
    """Everything the report reads; each table is None when no such file was among the inputs."""

    runs: list[Run] = field(default_factory=list)
    solves: pd.DataFrame | None = None
    scaling: pd.DataFrame | None = None
    benchmarks: pd.DataFrame | None = None
    theorem1: pd.DataFrame | None = None
    pareto: list[Path] = field(default_factory=list)
    environment: dict | None = None

    def empty(self) -> bool:
        tables = (self.solves, self.scaling, self.benchmarks, self.theorem1)
        return not (self.runs or self.pareto or any(t is not None for t in tables))


def _concat(a: pd.DataFrame | None, b: pd.DataFrame) -> pd.DataFrame:
    return b if a is None else pd.concat([a, b], ignore_index=True)


def _scalar(v: Any) -> bool:
    return v is None or isinstance(v, (int, float, str, bool))


def benchmark_rows(file: Path, data: dict) -> pd.DataFrame:
    """One row per benchmark of a (checked) pytest-benchmark file; scalar ``extra_info`` as ``extra_<key>``."""
    rows = []
    for b in data["benchmarks"]:
        params, stats = b.get("params") or {}, b["stats"]
        extra = b.get("extra_info") or {}
        rows.append({
            "file": str(file), "group": b.get("group") or "", "name": b["name"],
            "solver": params.get("config") or params.get("solver_name") or params.get("solver") or "",
            "median_s": stats["median"], "min_s": stats.get("min"), "iqr_s": stats.get("iqr"),
            "rounds": stats.get("rounds"), **{f"extra_{k}": v for k, v in extra.items() if _scalar(v)},
        })
    return pd.DataFrame(rows)


def _is_benchmark(data: Any) -> bool:
    return isinstance(data, dict) and ("benchmarks" in data or "machine_info" in data)


def _add_json(res: Results, file: Path, explicit: bool) -> None:
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        if not explicit:
            return  # some other JSON file in a searched directory
        raise ResultFileError(file, "file", f"not valid JSON ({exc})") from None
    if _is_benchmark(data):
        res.benchmarks = _concat(res.benchmarks, benchmark_rows(file, check_object(data, BENCHMARK, file)))
    elif explicit:
        raise ResultFileError(file, "file", "not a pytest-benchmark JSON file (no 'benchmarks', 'machine_info')")


def _add_file(res: Results, file: Path, explicit: bool) -> None:
    name = file.name
    if name == "solves.csv":
        res.solves = _concat(res.solves, read_table(file, SOLVES))
    elif name == "scaling.csv":
        res.scaling = _concat(res.scaling, read_table(file, SCALING))
    elif name == "environment.json":
        res.environment = read_json(file, ENVIRONMENT)
    elif name == "pareto.csv":
        read_table(file, PARETO)
        res.pareto.append(file)
    elif name.startswith("theorem1") and name.endswith(".jsonl"):
        cases = read_jsonl(file, THEOREM1)
        if cases:
            res.theorem1 = _concat(res.theorem1, pd.DataFrame(cases))
    elif name.endswith(".json") and name not in (*RUN_FILES, MANIFEST_FILE):
        _add_json(res, file, explicit)
    elif explicit:
        raise ResultFileError(file, "file", "not a result file this report reads")


def _add_directory(res: Results, root: Path) -> None:
    run_dirs = sorted({f.parent for f in root.rglob("run.json")} | ({root} if (root / "run.json").is_file() else set()))
    res.runs += [load_run(d) for d in run_dirs]
    for f in sorted(root.rglob("*")):
        if f.is_file() and f.parent not in run_dirs:
            _add_file(res, f, explicit=False)


def load_results(paths: Sequence[str | Path]) -> Results:
    """Every result file under ``paths``; a missing path or a malformed file raises ResultFileError."""
    res = Results()
    for p in map(Path, paths):
        if not p.exists():
            raise ResultFileError(p, "path", "does not exist")
        if p.is_file() and p.name not in (*RUN_FILES, MANIFEST_FILE):
            _add_file(res, p, explicit=True)
        else:
            _add_directory(res, p.parent if p.is_file() else p)
    if res.empty():
        raise ResultFileError(", ".join(map(str, paths)), "inputs",
                              "no result files found (closed-loop runs, solves.csv, scaling.csv, benchmark JSON, "
                              "theorem1*.jsonl, pareto.csv)")
    return res
