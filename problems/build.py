"""The one entry point from a scenario to its compiled problem: plain (11)-(13) or Section V (25)."""

from __future__ import annotations

from problems.error_dynamics import build_error_problem
from problems.mompc import build_plain_problem
from problems.problem import MOMPCProblem
from problems.scenario import Scenario


def build_problem(scenario: Scenario) -> MOMPCProblem:
    """Compile a scenario into its OCP (one call per scenario; reuse the result)."""
    if scenario.coordinates == "error":
        return build_error_problem(scenario)
    return build_plain_problem(scenario)
