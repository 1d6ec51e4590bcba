"""Solver backends: each takes a problems.ocp.OCP and returns a solvers.result.SolveResult."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from solvers.result import SolveResult


class Solver(Protocol):
    name: str

    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult: ...


def _ipopt(options: dict[str, Any]) -> Solver:
    from solvers.ipopt import IpoptSolver

    return IpoptSolver(options)


SOLVERS = {"ipopt": _ipopt}


def make_solver(name: str, options: dict[str, Any] | None = None) -> Solver:
    """A backend by its CLI name; options are the scenario's ``[solver]`` table."""
    if name not in SOLVERS:
        raise ScenarioError("--solver", f"unknown solver {name!r} (available: {', '.join(SOLVERS)})")
    return SOLVERS[name](dict(options or {}))
