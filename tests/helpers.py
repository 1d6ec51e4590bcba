"""Shared test helpers: the built-in scenarios, compiled."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from problems.build import build_problem
from problems.scenario import load_builtin

SCENARIOS = Path(str(resources.files("problems") / "scenarios"))  # the built-in scenario files


def problem_for(name: str, **changes):
    """The compiled problem of the built-in scenario ``name``, with Scenario fields changed."""
    scenario = load_builtin(name)
    return build_problem(scenario.with_(**changes) if changes else scenario)
