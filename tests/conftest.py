from __future__ import annotations

from pathlib import Path

import pytest

from problems.mompc import build_problem
from problems.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


@pytest.fixture(scope="session")
def scenario_dir() -> Path:
    return SCENARIOS


def problem_for(name: str, **changes):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    return build_problem(scenario.with_(**changes) if changes else scenario)
