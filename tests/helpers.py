"""Shared test helpers: the example scenarios, compiled."""

from __future__ import annotations

from pathlib import Path

from problems.mompc import build_problem
from problems.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def problem_for(name: str, **changes):
    """The compiled problem of ``scenarios/<name>.toml``, with Scenario fields changed."""
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    return build_problem(scenario.with_(**changes) if changes else scenario)
