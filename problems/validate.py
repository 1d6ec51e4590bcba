"""Checks of user-supplied values; each failure names its field (``ScenarioError``)."""

from __future__ import annotations

import math
from typing import Any

from problems.errors import ScenarioError


# No quantity of this problem is meaningful beyond this magnitude; larger values only
# overflow inside the solvers.
MAX_MAGNITUDE = 1e12


def number(key: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    """A finite real number of magnitude ≤ MAX_MAGNITUDE (a bool is a typo, not a number)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(key, f"must be a number, got {value!r}")
    try:
        value = float(value)
    except OverflowError:
        raise ScenarioError(key, "must be finite") from None
    if not math.isfinite(value):
        raise ScenarioError(key, f"must be finite, got {value}")
    if abs(value) > MAX_MAGNITUDE:
        raise ScenarioError(key, f"magnitude must be <= {MAX_MAGNITUDE:g}, got {value:g}")
    if positive and value <= 0:
        raise ScenarioError(key, f"must be > 0, got {value:g}")
    if nonneg and value < 0:
        raise ScenarioError(key, f"must be >= 0, got {value:g}")
    return value


TOLERANCE_RANGE = (1e-14, 1e-2)  # a solver tolerance outside it is either unattainable or no solve at all


def tolerance(key: str, value: Any) -> float:
    """A solver tolerance in TOLERANCE_RANGE."""
    value = number(key, value, positive=True)
    lo, hi = TOLERANCE_RANGE
    if not lo <= value <= hi:
        raise ScenarioError(key, f"must lie in [{lo:g}, {hi:g}], got {value:g}")
    return value


def vector(key: str, value: Any, n: int, **kw: bool) -> tuple[float, ...]:
    """A list of exactly n numbers."""
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ScenarioError(key, f"must be a list of {n} numbers")
    return tuple(number(key, v, **kw) for v in value)


def integer(key: str, value: Any, lo: int, hi: int) -> int:
    """An integer in [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ScenarioError(key, f"must be an integer in [{lo}, {hi}], got {value!r}")
    return value


def choice(key: str, value: Any, choices: tuple[str, ...]) -> str:
    """One of the listed strings."""
    if not isinstance(value, str) or value not in choices:
        raise ScenarioError(key, f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value


def flag(key: str, value: Any) -> bool:
    """true or false (a 0 or 1 is a typo, not a flag)."""
    if not isinstance(value, bool):
        raise ScenarioError(key, f"must be true or false, got {value!r}")
    return value
