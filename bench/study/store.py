"""The study store: DIR/study.sqlite (WAL), table ``runs``, one row per finished run; trajectories per run.

* ``runs``: one row per run, inserted in one transaction when the run ends (after its trajectory
  file is in place), keyed by ``run_key`` (PRIMARY KEY: never two rows of one run). A killed study
  loses at most the runs in flight; their trajectory files, if any, are overwritten on the re-run.
* ``environments``: the machine and versions (bench/environment.py) once per distinct value;
  ``runs.environment`` holds its id.
* ``DIR/trajectories/<run_key>.parquet`` (pyarrow installed) or ``.csv`` (otherwise): the per-step
  rows of the run (the columns of trajectory.csv), written under a temporary name and renamed.
* ``DIR/scenarios/<family>-<scenario_id>.toml``: every generated scenario as a scenario file.
* ``DIR/study.json``: the spec, the run keys of the study as last run, the engine.

The columns (COLUMNS) are documented in docs/formats.md (``mompc study``).
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import sqlite3
import tempfile
from pathlib import Path
from typing import Any, Iterable

from bench.serialize import dumps, write_csv, write_json

STORE = "study.sqlite"
MANIFEST = "study.json"
SCHEMA_VERSION = 1
# (name, SQL type): the ``runs`` table.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("run_key", "TEXT PRIMARY KEY"), ("study", "TEXT"), ("family", "TEXT"), ("scenario_id", "TEXT"),
    ("scenario_file", "TEXT"), ("reproducible", "INTEGER"), ("plant", "TEXT"), ("axis_values", "TEXT"),
    ("role", "TEXT"), ("solver", "TEXT"), ("backend", "TEXT"), ("options", "TEXT"), ("repeat", "INTEGER"),
    ("formulation", "TEXT"), ("horizon", "INTEGER"), ("dt", "REAL"), ("path_type", "TEXT"),
    ("status", "TEXT"), ("message", "TEXT"), ("steps_planned", "INTEGER"), ("steps", "INTEGER"),
    ("failed_steps", "INTEGER"), ("step_statuses", "TEXT"),
    ("first_solve_ms", "REAL"), ("median_solve_ms", "REAL"), ("p95_solve_ms", "REAL"), ("max_solve_ms", "REAL"),
    ("mean_solve_ms", "REAL"), ("median_all_ms", "REAL"), ("log_shifted_sum", "REAL"),
    ("ok_within_100us", "INTEGER"), ("ok_within_1ms", "INTEGER"), ("ok_within_10ms", "INTEGER"),
    ("ok_within_dt", "INTEGER"),
    ("rms_path_error", "REAL"), ("final_path_error", "REAL"), ("mean_surge_last_5s", "REAL"),
    ("max_bound_violation", "REAL"), ("convergence_time_s", "REAL"), ("integrated_path_error", "REAL"),
    ("control_effort", "REAL"), ("u_ref", "REAL"),
    ("wall_s", "REAL"), ("cpu_s", "REAL"), ("build_s", "REAL"), ("cached", "INTEGER"), ("trajectory", "TEXT"),
    ("worker", "TEXT"), ("workers", "INTEGER"), ("engine", "TEXT"),
    ("started_at", "TEXT"), ("finished_at", "TEXT"), ("environment", "TEXT"),
    ("summary", "TEXT"), ("run_meta", "TEXT"), ("record", "TEXT"),
)
NAMES = tuple(c for c, _ in COLUMNS)
FAILURE_STATUSES = ("failed", "error", "timeout", "crashed", "diverged", "non_finite", "bound_violation")
TRAJECTORY_FORMAT = "parquet" if importlib.util.find_spec("pyarrow") is not None else "csv"


def iso(t: float | None) -> str | None:
    if t is None:
        return None
    from datetime import datetime, timezone

    return datetime.fromtimestamp(t, timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def connect(folder: Path) -> sqlite3.Connection:
    """The store of a study folder (created on first use), WAL journal, one row per finished run."""
    db = sqlite3.connect(folder / STORE, timeout=60, isolation_level=None)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=NORMAL")  # WAL: a committed run survives a killed process
    db.execute(f"CREATE TABLE IF NOT EXISTS runs ({', '.join(f'{c} {t}' for c, t in COLUMNS)})")
    have = {r[1] for r in db.execute("PRAGMA table_info(runs)")}
    for c, t in COLUMNS:  # a store from an earlier version: add what is missing
        if c not in have:
            db.execute(f"ALTER TABLE runs ADD COLUMN {c} {t.replace('PRIMARY KEY', '')}")
    db.execute("CREATE TABLE IF NOT EXISTS environments (id TEXT PRIMARY KEY, value TEXT)")
    db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
    db.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
    return db


def finished(db: sqlite3.Connection) -> set[str]:
    return {r[0] for r in db.execute("SELECT run_key FROM runs")}


def put_environment(db: sqlite3.Connection, env: dict) -> str:
    from bench.study.spec import digest

    key = digest(env, 12)
    db.execute("INSERT OR IGNORE INTO environments VALUES (?, ?)", (key, dumps(env)))
    return key


def _sql(value: Any) -> Any:
    if isinstance(value, (dict, list, tuple)):
        return dumps(value, sort_keys=True)
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "item"):  # numpy scalars
        return _sql(value.item())
    return value


def insert(db: sqlite3.Connection, row: dict) -> None:
    """One finished run, in one transaction (INSERT OR REPLACE: a run written twice stays one row)."""
    values = [_sql(row.get(c)) for c in NAMES]
    db.execute("BEGIN IMMEDIATE")
    try:
        db.execute(f"INSERT OR REPLACE INTO runs ({', '.join(NAMES)}) VALUES ({', '.join('?' * len(NAMES))})", values)
        db.execute("COMMIT")
    except BaseException:
        db.execute("ROLLBACK")
        raise


def write_trajectory(folder: Path, run_key: str, rows: list[dict], columns: tuple[str, ...]) -> str:
    """The run's per-step rows as DIR/trajectories/<run_key>.<parquet|csv>, atomically; its relative path."""
    sub = folder / "trajectories"
    sub.mkdir(exist_ok=True)
    if TRAJECTORY_FORMAT == "parquet":
        import pandas as pd

        target = sub / f"{run_key}.parquet"
        df = pd.DataFrame([{c: r.get(c) for c in columns} for r in rows], columns=list(columns))
        fd, tmp = tempfile.mkstemp(dir=sub, prefix=f".{target.name}.", suffix=".tmp")
        os.close(fd)
        try:
            df.to_parquet(tmp, index=False)
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    else:
        target = sub / f"{run_key}.csv"
        write_csv(target, columns, rows)
    return str(target.relative_to(folder))


def read_trajectory(folder: Path, relative: str):
    import pandas as pd

    path = folder / relative
    return pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)


def write_manifest(folder: Path, manifest: dict) -> None:
    write_json(folder / MANIFEST, manifest)


def read_manifest(folder: Path) -> dict:
    return json.loads((folder / MANIFEST).read_text(encoding="utf-8"))


def rows(db: sqlite3.Connection, keys: Iterable[str] | None = None) -> list[dict]:
    cur = db.execute(f"SELECT {', '.join(NAMES)} FROM runs")
    out = [dict(zip(NAMES, r)) for r in cur]
    if keys is not None:
        keep = set(keys)
        out = [r for r in out if r["run_key"] in keep]
    return out


def clear(folder: Path) -> None:
    """--fresh: the store, the manifest and the trajectories go (scenario files are rewritten anyway)."""
    for name in (STORE, STORE + "-wal", STORE + "-shm", MANIFEST):
        (folder / name).unlink(missing_ok=True)
    sub = folder / "trajectories"
    if sub.is_dir():
        for f in sub.iterdir():
            f.unlink()
