"""JSON output: numpy values as plain numbers, non-finite numbers as null (valid JSON)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np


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
    Path(path).write_text(dumps(value, indent=2) + "\n")
