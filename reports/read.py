"""One reader for every result file: typed columns and keys, one exception type.

Public API (``bench`` uses it too; formats in docs/formats.md and docs/validation.md):

* :class:`ResultFileError` (a ``ValueError``): every malformed input raises it, with the
  message ``<file>: <field>: <what is wrong>``; attributes ``file``, ``field``, ``what``.
* :func:`read_table(file, schema) <read_table>`: a CSV result table as a DataFrame, in the
  file's column order. Cell types by the schema: ``"float"`` → float64 (missing → NaN),
  ``"int"`` → pandas nullable ``Int64`` (integral floats such as ``5.0`` accepted),
  ``"bool"`` → pandas nullable ``"boolean"`` (``True``/``False``, any case, or 1/0),
  ``"str"`` → strings (missing → NaN). An empty cell and the text ``nan`` (any case) are
  missing in every column. Columns the schema does not name are read as numbers when
  every cell is one, else as strings. Raises on a missing file, a missing required
  column, a duplicated column, a cell that is not of its column's type, and a row with
  fewer (cut short) or more fields than the header, and an empty cell in a column the schema
  lists in ``not_null``.
* :func:`read_json(file, schema) <read_json>` and :func:`read_jsonl(file, schema) <read_jsonl>`:
  a JSON object (a list of objects, one a line), checked against an :class:`ObjectSchema`:
  required keys present, every known key of its type (``null`` only where allowed); unknown
  keys are kept as they are. Numbers are returned as floats, integers as ints.
* :func:`check_object`: the same check on an object already in memory.
* :func:`true_mask`: a column as a numpy bool array, True exactly where the cell is True.
* Schemas: :data:`TRAJECTORY`, :data:`PATH`, :data:`SOLVES`, :data:`SCALING`, :data:`PARETO`,
  :data:`CLAIMS`, :data:`EXPERIMENTS` (CSV); :data:`RUN` (with :data:`BACKEND_RECORD` and
  :data:`VEHICLE`), :data:`SUMMARY`, :data:`ENVIRONMENT`, :data:`BENCHMARK`,
  :data:`THEOREM1`, :data:`MANIFEST` (JSON; a run directory's :data:`RUN_FILES`
  and :data:`MANIFEST_FILE`). ``schema.requiring(*names)`` gives a copy with more required
  columns or keys.

Example::

    from reports.read import TRAJECTORY, read_table, true_mask
    traj = read_table(run_dir / "trajectory.csv", TRAJECTORY)
    failed = ~true_mask(traj["success"])

This module imports nothing from ``problems``, ``solvers`` or ``bench``.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Union

import numpy as np
import pandas as pd

CELL_TYPES = ("float", "int", "bool", "str")
_MISSING = ("", "nan")
_TRUE, _FALSE = ("true", "1", "1.0"), ("false", "0", "0.0")


class ResultFileError(ValueError):
    """A result file that cannot be read as its format says: ``<file>: <field>: <what is wrong>``."""

    def __init__(self, file: str | Path, field: str, what: str) -> None:
        super().__init__(f"{file}: {field}: {what}")
        self.file, self.field, self.what = str(file), field, what


# ---------------------------------------------------------------------------- schemas


@dataclass(frozen=True)
class TableSchema:
    """A CSV table: its columns' cell types, the required ones, and typed column-name prefixes."""

    name: str
    columns: Mapping[str, str]
    required: tuple[str, ...] = ()
    prefixes: Mapping[str, str] = field(default_factory=dict)
    not_null: tuple[str, ...] = ()  # columns whose every cell must have a value

    def type_of(self, column: str) -> str | None:
        if column in self.columns:
            return self.columns[column]
        return next((t for p, t in self.prefixes.items() if column.startswith(p)), None)

    def requiring(self, *names: str) -> "TableSchema":
        return replace(self, required=tuple(dict.fromkeys((*self.required, *names))))


@dataclass(frozen=True)
class ListOf:
    """A JSON list whose items are of ``item`` (a type name or a schema), of ``length`` if given."""

    item: "JsonType"
    length: int | None = None


@dataclass(frozen=True)
class MapOf:
    """A JSON object with free keys whose values are of ``value``."""

    value: "JsonType"
    nullable: bool = False


@dataclass(frozen=True)
class Key:
    """One key of a JSON object: its type, whether it must be there, whether it may be null."""

    type: "JsonType"
    required: bool = False
    nullable: bool = False


@dataclass(frozen=True)
class ObjectSchema:
    name: str
    keys: Mapping[str, Key]

    def requiring(self, *names: str) -> "ObjectSchema":
        keys = dict(self.keys)
        for n in names:
            keys[n] = replace(keys.get(n, Key("any")), required=True)
        return replace(self, keys=keys)


# "number" (int or float, returned as float), "integer", "boolean", "string", "object", "list", "any"
JsonType = Union[str, ListOf, MapOf, ObjectSchema]


def _req(t: JsonType, nullable: bool = False) -> Key:
    return Key(t, required=True, nullable=nullable)


def _opt(t: JsonType, nullable: bool = True) -> Key:
    return Key(t, required=False, nullable=nullable)


def _floats(*names: str) -> dict[str, str]:
    return {n: "float" for n in names}


TRAJECTORY = TableSchema(
    "trajectory.csv",
    {**_floats("t", "x", "y", "psi", "u", "v", "r", "s", "Fu", "Fv", "Fr", "vs", "alpha", "nu", "J1", "J2",
               "solve_time_s", "J1_star", "delta", "sdot"),
     "status": "str", "success": "bool", "iterations": "int"},
    required=("t", "x", "y", "u", "Fu", "Fv", "Fr", "vs", "J1", "J2", "J1_star", "solve_time_s", "success"),
    prefixes={"stat_": "float", "ctrl_": "float"},
)
PATH = TableSchema("path.csv", _floats("s", "x", "y"), required=("s", "x", "y"))
SOLVES = TableSchema(
    "solves.csv",
    {"scenario": "str", "solver": "str", "backend": "str", "case": "str", "start": "str", "step": "int",
     "status": "str", "success": "bool", "iterations": "int", "agrees": "bool",
     **_floats("t", "solve_time_s", "objective", "ref_objective", "objective_gap_rel", "u_gap_rel", "kkt",
               "agreement_tol")},
    required=("scenario", "solver", "case", "start", "success", "solve_time_s", "objective_gap_rel", "kkt"),
)
SCALING = TableSchema(
    "scaling.csv",
    {"scenario": "str", "solver": "str", "backend": "str", "horizon": "int", "steps": "int", "failed_steps": "int",
     "status": "str", **_floats("median_step_s", "p95_step_s", "max_step_s", "median_iterations")},
    required=("scenario", "solver", "horizon", "median_step_s"),
)
PARETO = TableSchema(
    "pareto.csv",
    {"trace": "str", "scenario": "str", "solver": "str", "horizon": "int", "success": "bool", "status": "str",
     **_floats("epsilon", "nu", "alpha", "J1", "J2", "dist", "J2_lo_at_J1", "front_gap")},
    required=("trace", "scenario", "solver", "horizon", "epsilon", "nu", "alpha", "J1", "J2", "success", "status",
              "dist", "J2_lo_at_J1", "front_gap"),
    not_null=("trace", "success"),
)
CLAIMS = TableSchema(
    "claims.csv",
    {"solver": "str", "claim": "str", "conventions": "str", "variant": "str", "measured": "str", "criterion": "str",
     "holds": "bool"},
    required=("claim", "conventions", "measured", "criterion", "holds"),
)
EXPERIMENTS = TableSchema(
    "experiments.csv",
    {"run": "str", "purpose": "str", "formulation": "str", "conventions": "str", "variant": "str",
     "input_reference": "str", "feedforward": "str", "coordinates": "str", "epsilon": "str",
     "convergence_time_s": "float", "mean_surge_last_5s": "float", "J1_star_increases": "int", "failed_steps": "int"},
    required=("run", "purpose", "epsilon", "mean_surge_last_5s", "J1_star_increases"),
)

VEHICLE_PARAMETERS = ("M_u", "M_v", "M_r", "X_u", "Y_v", "N_r", "D_u", "D_v", "D_r")
VEHICLE = ObjectSchema("vehicle", {n: _req("number") for n in VEHICLE_PARAMETERS})
BACKEND_RECORD = ObjectSchema("backend_record", {
    "name": _req("string"), "label": _req("string"), "method": _opt("string"), "options": _opt("object"),
    "agreement_tol": _req("number"), "approximate": _opt("string"), "reference": _req("boolean"),
    "capabilities": _opt(MapOf("boolean")),
    "stats": _opt(MapOf(ObjectSchema("stat", {"unit": _opt("string"), "meaning": _opt("string")}))),
})
RUN = ObjectSchema("run.json", {
    "formulation": _req("string"), "u_ref": _req("number"), "force_max": _req(ListOf("number", 3)),
    "vs_min": _req("number", nullable=True), "vs_max": _req("number", nullable=True),
    "label": _opt("string"), "scenario": _opt("string"), "solver": _opt("string"), "backend": _opt("string"),
    "conventions": _opt("string"), "switches": _opt("object"), "beta": _opt("number"), "alpha": _opt("number"),
    "horizon": _opt("integer"), "dt": _opt("number"), "weights": _opt("string"), "path": _opt("object"),
    "coordinates": _opt("string"), "solver_options": _opt("object"),
    "backend_record": _opt(BACKEND_RECORD), "vehicle": _opt(VEHICLE), "run_key": _opt("string"),
    "plant": _opt("object"),
})
SUMMARY = ObjectSchema("summary.json", {
    **{k: _opt("integer") for k in ("steps", "failed_steps", "J1_star_increases")},
    "inputs_within_bounds": _opt("boolean"), "run_status": _opt("string"),
    **{k: _opt("number") for k in (
        "final_path_error", "rms_path_error_second_half", "mean_surge_last_5s", "max_abs_force", "min_vs",
        "median_solve_time_s", "p95_solve_time_s", "max_solve_time_s", "convergence_time_s",
        "integrated_path_error", "max_constraint_violation", "failed_fraction", "mean_solve_time_s",
        "max_iterations", "mean_iterations")},
})
# A run directory's manifest, written last by the run's writer: the run key (also in run.json) and the
# sha256 of each of RUN_FILES. A directory is read only when its manifest is complete and matches.
RUN_FILES = ("trajectory.csv", "summary.json", "path.csv", "run.json")
MANIFEST_FILE = "manifest.json"
MANIFEST = ObjectSchema("manifest.json", {
    "run_key": _req("string"), "files": _req(MapOf("string")), "complete": _req("boolean"),
})
ENVIRONMENT = ObjectSchema("environment.json", {
    "date_utc": _req("string"), "cpu_model": _req("string", True), "cpu_count": _req("integer", True),
    "affinity_cpus": _req("integer", True), "platform": _req("string"), "python": _req("string"),
    "packages": _req(MapOf("string", nullable=True)), "git_commit": _req("string", True),
    "git_dirty": _req("boolean", True),
})
BENCHMARK_ENTRY = ObjectSchema("benchmark", {
    "name": _req("string"), "group": _opt("string"), "params": _opt("object"),
    "stats": _req(ObjectSchema("stats", {"median": _req("number"), "min": _opt("number"), "iqr": _opt("number"),
                                         "rounds": _opt("integer")})),
    "extra_info": _opt(ObjectSchema("extra_info", {"reference": _opt("boolean"), "agreement_tol": _opt("number")})),
})
BENCHMARK = ObjectSchema("pytest-benchmark JSON", {
    "machine_info": _req("object"), "benchmarks": _req(ListOf(BENCHMARK_ENTRY)),
})
_STAGE = ObjectSchema("stage", {"status": _opt("string"), "success": _opt("boolean")})
_WS_CHECK = ObjectSchema("ws check", {"status": _opt("string"), "success": _opt("boolean"), "rel_dU": _opt("number")})
THEOREM1 = ObjectSchema("theorem1 case", {
    "backend": _req("string"), "scenario": _req("string"), "epsilon": _req("number"), "horizon": _opt("integer"),
    "cq_fails": _opt("boolean"), "active": _opt("boolean"), "all_success": _opt("boolean"),
    **{k: _opt("number") for k in ("delta", "J1_star", "J1", "J2", "nu", "nu_solver", "nu_problem", "alpha",
                                   "kkt_lo", "kkt_ws_at_lo")},
    "stage1": _opt(_STAGE), "stage2": _opt(_STAGE), "warm": _opt(_WS_CHECK), "cold": _opt(_WS_CHECK),
    "failure": _opt("string"),
})


# ---------------------------------------------------------------------------- CSV


def _rows(file: Path) -> tuple[list[str], list[list[str]], list[int]]:
    """Header, rows and their line numbers; blank lines skipped; every row as long as the header."""
    if not file.is_file():
        raise ResultFileError(file, "file", "missing" if not file.exists() else "not a file")
    try:
        with open(file, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            rows, lines = [], []
            for row in reader:
                if row:
                    rows.append(row)
                    lines.append(reader.line_num)
    except UnicodeDecodeError:
        raise ResultFileError(file, "encoding", "not UTF-8 text") from None
    except csv.Error as exc:
        raise ResultFileError(file, f"line {reader.line_num}", f"not a CSV row ({exc})") from None
    if not header:
        raise ResultFileError(file, "header", "empty file, no header row")
    for row, line in zip(rows, lines):
        if len(row) != len(header):
            what = "cut short" if len(row) < len(header) else "too many fields"
            raise ResultFileError(file, f"line {line}", f"{len(row)} fields, the header has {len(header)} ({what})")
    return header, rows, lines


def _missing(cell: str) -> bool:
    return cell.strip().lower() in _MISSING


def _number(cell: str) -> float:
    s = cell.strip()
    if "_" in s:
        raise ValueError(s)
    return float(s)


def _cell(kind: str, cell: str) -> Any:
    """One non-missing cell as ``kind``; ValueError when it is not one."""
    if kind == "float":
        return _number(cell)
    if kind == "int":
        v = _number(cell)
        # counts and iterations: whole numbers that float64 (and so pandas' Int64) holds exactly
        if not (math.isfinite(v) and v == int(v) and abs(v) <= _INT_MAX):
            raise ValueError(cell)
        return int(v)
    if kind == "bool":
        s = cell.strip().lower()
        if s in _TRUE or s in _FALSE:
            return s in _TRUE
        raise ValueError(cell)
    return cell


_INT_MAX = 2**53
_WHAT = {"float": "not a number", "int": "not an integer (or beyond ±2**53)", "bool": "not a boolean (True or False)"}
_DTYPE = {"float": "float64", "int": "Int64", "bool": "boolean"}


def _string_dtype() -> Any:
    try:
        return pd.StringDtype(na_value=np.nan)
    except TypeError:  # pandas < 2.3
        return object


def _column(file: Path, name: str, cells: list[str], lines: list[int], kind: str | None,
            not_null: bool = False) -> pd.Series:
    if kind is None:  # a column the schema does not name: numbers if every cell is one
        try:
            return _column(file, name, cells, lines, "float")
        except ResultFileError:
            kind = "str"
    values: list[Any] = []
    for cell, line in zip(cells, lines):
        if _missing(cell):
            if not_null:
                raise ResultFileError(file, name, f"line {line}: empty, but this column needs a value in every row")
            values.append(None)
            continue
        try:
            values.append(_cell(kind, cell))
        except (ValueError, OverflowError):
            raise ResultFileError(file, name, f"line {line}: {cell!r} is {_WHAT[kind]}") from None
    if kind == "str":
        return pd.Series(values, dtype=_string_dtype(), name=name)
    if kind == "float":
        return pd.Series([np.nan if v is None else v for v in values], dtype="float64", name=name)
    return pd.Series(pd.array(values, dtype=_DTYPE[kind]), name=name)


def read_table(file: str | Path, schema: TableSchema) -> pd.DataFrame:
    """The CSV table ``file`` with typed columns (see the module docstring); raises ResultFileError."""
    file = Path(file)
    header, rows, lines = _rows(file)
    seen: set[str] = set()
    for name in header:
        if name in seen:
            raise ResultFileError(file, name, "duplicated column")
        seen.add(name)
    missing = [c for c in schema.required if c not in seen]
    if missing:
        raise ResultFileError(file, missing[0], f"missing column (the table lacks column(s) {', '.join(missing)})")
    columns = list(zip(*rows)) if rows else [()] * len(header)
    data = {name: _column(file, name, list(col), lines, schema.type_of(name), name in schema.not_null)
            for name, col in zip(header, columns)}
    return pd.DataFrame(data, columns=header)


def true_mask(col: pd.Series) -> np.ndarray:
    """True exactly where the cell is True (missing and False are False), as a numpy bool array."""
    return np.array([v is True or v is np.True_ for v in col.astype(object)], dtype=bool)


# ---------------------------------------------------------------------------- JSON


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    for t, name in ((bool, "boolean"), (int, "integer"), (float, "number"), (str, "string"), (list, "list"),
                    (dict, "object")):
        if isinstance(value, t):
            return name
    return type(value).__name__


def _a(word: str) -> str:
    return f"{'an' if word[0] in 'aeiou' else 'a'} {word}"


def _scalar(t: str, value: Any) -> Any:
    """``value`` as the scalar JSON type ``t``; TypeError when it is not one."""
    kind = _kind(value)
    if t == "any":
        return value
    if t == "number" and kind in ("integer", "number"):
        return float(value)
    if t == "integer" and (kind == "integer" or (kind == "number" and float(value).is_integer())):
        return int(value)
    if t == kind and t in ("boolean", "string", "list", "object"):
        return value
    shown = json.dumps(value)
    shown = shown if len(shown) <= 40 else shown[:37] + "..."
    raise TypeError(f"{shown} is {_a(kind)}, not {_a(t)}")


def _check(file: Path, where: str, t: JsonType, value: Any) -> Any:
    if isinstance(t, ObjectSchema):
        return check_object(value, t, file, where)
    if isinstance(t, ListOf):
        if not isinstance(value, list):
            raise ResultFileError(file, where, f"{_a(_kind(value))}, not a list")
        if t.length is not None and len(value) != t.length:
            raise ResultFileError(file, where, f"{len(value)} entries, not {t.length}")
        return [_check(file, f"{where}[{i}]", t.item, v) for i, v in enumerate(value)]
    if isinstance(t, MapOf):
        if not isinstance(value, dict):
            raise ResultFileError(file, where, f"{_a(_kind(value))}, not an object")
        return {k: None if (v is None and t.nullable) else _check(file, f"{where}.{k}", t.value, v)
                for k, v in value.items()}
    try:
        return _scalar(t, value)
    except TypeError as exc:
        raise ResultFileError(file, where, str(exc)) from None


def check_object(obj: Any, schema: ObjectSchema, file: str | Path, where: str = "") -> dict:
    """``obj`` checked against ``schema`` (``where`` names it inside ``file``); a new dict, unknown keys kept."""
    file = Path(file)
    if not isinstance(obj, dict):
        raise ResultFileError(file, where or "top level", f"{_a(_kind(obj))}, not an object ({schema.name})")
    out = dict(obj)
    for name, key in schema.keys.items():
        path = f"{where}.{name}" if where else name
        if name not in obj:
            if key.required:
                raise ResultFileError(file, path, "missing key")
            continue
        value = obj[name]
        if value is None:
            if not key.nullable:
                raise ResultFileError(file, path, "null, not allowed here")
            continue
        out[name] = _check(file, path, key.type, value)
    return out


def _load_text(file: Path) -> str:
    if not file.is_file():
        raise ResultFileError(file, "file", "missing" if not file.exists() else "not a file")
    try:
        return file.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ResultFileError(file, "encoding", "not UTF-8 text") from None


def read_json(file: str | Path, schema: ObjectSchema) -> dict:
    """The JSON object in ``file``, checked against ``schema``; raises ResultFileError."""
    file = Path(file)
    try:
        data = json.loads(_load_text(file))
    except json.JSONDecodeError as exc:
        raise ResultFileError(file, f"line {exc.lineno}", f"not valid JSON ({exc.msg})") from None
    return check_object(data, schema, file)


def read_jsonl(file: str | Path, schema: ObjectSchema) -> list[dict]:
    """One JSON object a line (blank lines skipped), each checked against ``schema``; raises ResultFileError."""
    file = Path(file)
    out = []
    for n, line in enumerate(_load_text(file).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            data = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ResultFileError(file, f"line {n}", f"not valid JSON ({exc.msg})") from None
        out.append(check_object(data, schema, file, f"line {n}"))
    return out
