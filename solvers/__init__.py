"""Solver backends: each takes a problems.ocp.OCP and returns a solvers.result.SolveResult.

Every backend is one record in solvers/registry.py's sense, declared by its own module
(docs/backends.md). This package gives the registry's functions and one guarded call.
"""

from __future__ import annotations

import time

import numpy as np

from problems.ocp import OCP, Guess, Scalarization
from solvers.registry import (  # noqa: F401 - the package's interface
    Backend, Capabilities, Configuration, Solver, Stat, Variant, available_labels, backend, backends, configuration,
    configurations, configurations_of, labels, make_solver, reference, reference_backend, register, tight_options,
)
from solvers.result import SolveResult


def guarded_solve(solver: Solver, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization,
                  guess: Guess) -> SolveResult:
    """``solver.solve``, with an exception inside the backend (a bug) returned as a failure status.

    A problem outside the capabilities its backend record declares gets ``unsupported: <what>``
    without a call (a solver of no registered backend, e.g. a test double, is called as it is).
    """
    started = time.perf_counter()
    record = backends().get(getattr(solver, "name", ""))
    why = record.capabilities.unsupported(ocp, scal) if record is not None else None
    if why is not None:
        return SolveResult.failure(solver.name, ocp, guess, why)
    try:
        return solver.solve(ocp, x0, P, scal, guess)
    except Exception as exc:  # noqa: BLE001 - a backend's bug is a recorded outcome, never a crash of the run
        status = f"error: {type(exc).__name__}: {exc}".splitlines()[0]
        return SolveResult.failure(getattr(solver, "name", "?"), ocp, guess, status, time.perf_counter() - started)
