"""Writing result files: JSON with numpy values as plain numbers, CSV with one cell format.

Non-finite numbers are ``null`` in JSON and an empty cell in CSV, in every file.
Every file is written under a temporary name in its own directory and renamed into
place, so a killed run leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from reports.outpaths import write_text  # noqa: F401 - the one atomic writer, re-exported


def jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    return value


def dumps(value: Any, **kw: Any) -> str:
    return json.dumps(jsonable(value), allow_nan=False, **kw)


def write_json(path: str | Path, value: Any) -> None:
    write_text(path, dumps(value, indent=2) + "\n")


def cell(value: Any) -> str:
    """The CSV text of one value: empty for None and NaN, True/False, floats exactly (repr)."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (float, np.floating)):
        return "" if not math.isfinite(value) else repr(float(value))
    if isinstance(value, np.integer):
        return str(int(value))
    return str(value)


def write_csv(path: str | Path, columns: Sequence[str], rows: Iterable[dict]) -> None:
    """A CSV table with the given columns (keys of a row beyond them are not written)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([cell(row.get(c)) for c in columns])
    write_text(path, buf.getvalue())
