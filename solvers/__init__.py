"""Solver backends: each takes a problems.ocp.OCP and returns a solvers.result.SolveResult.

A backend is a class constructed from its options dict (a scenario's ``[solver]``
table; an unknown or malformed option raises ScenarioError naming ``solver.<key>``)
with a ``name`` and a ``solve`` method. Modules are imported on first use, so a
backend whose QP solver is not installed does not stop the others.
"""

from __future__ import annotations

import importlib
import time
from typing import Any, Protocol

import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from solvers.result import SolveResult


class Solver(Protocol):
    name: str

    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult: ...


# CLI name: (module, class, fixed constructor keywords)
SOLVERS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "ipopt": ("solvers.ipopt", "IpoptSolver", {}),
    "sqp-clarabel": ("solvers.sqp", "SQPSolver", {"qp": "clarabel"}),
    "sqp-piqp": ("solvers.sqp", "SQPSolver", {"qp": "piqp"}),
    "sqp-cvxpy-clarabel": ("solvers.sqp", "SQPSolver", {"qp": "cvxpy-clarabel"}),
    "sqp-cvxpy-piqp": ("solvers.sqp", "SQPSolver", {"qp": "cvxpy-piqp"}),
    "sqp-cvxpy-osqp": ("solvers.sqp", "SQPSolver", {"qp": "cvxpy-osqp"}),
    "pmp-newton": ("solvers.pmp", "PMPSolver", {"method": "newton"}),
    "pmp-cgmres": ("solvers.pmp", "PMPSolver", {"method": "cgmres"}),
}


def guarded_solve(solver: Solver, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization,
                  guess: Guess) -> SolveResult:
    """``solver.solve``, with an exception inside the backend (a bug) returned as a failure status."""
    started = time.perf_counter()
    try:
        return solver.solve(ocp, x0, P, scal, guess)
    except Exception as exc:  # noqa: BLE001 - a backend's bug is a recorded outcome, never a crash of the run
        status = f"error: {type(exc).__name__}: {exc}".splitlines()[0]
        return SolveResult.failure(getattr(solver, "name", "?"), ocp, guess, status, time.perf_counter() - started)


def available_solvers() -> list[str]:
    """The names whose backend module imports here."""
    names = []
    for name, (module, cls, _) in SOLVERS.items():
        try:
            getattr(importlib.import_module(module), cls)
        except (ImportError, AttributeError):
            continue
        names.append(name)
    return names


def make_solver(name: str, options: dict[str, Any] | None = None) -> Solver:
    """A backend by its CLI name; options are the scenario's ``[solver]`` table."""
    if name not in SOLVERS:
        raise ScenarioError("--solver", f"unknown solver {name!r} (available: {', '.join(SOLVERS)})")
    module, cls, fixed = SOLVERS[name]
    try:
        backend = getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError) as exc:
        raise ScenarioError("--solver", f"{name} is not available here ({exc})") from None
    return backend(dict(options or {}), **fixed)
