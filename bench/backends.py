"""The backend configurations a comparison runs, the reference, and what counts as agreement.

A configuration is a backend (its CLI name) with options, under a label: the
real-time-iteration mode of an SQP backend is a configuration of its own.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

from solvers import SOLVERS, Solver, available_solvers, make_solver

REFERENCE = "ipopt"
REFERENCE_OPTIONS = {"tol": 1e-10}  # the reference at tight tolerance

# Relative gap (f − f_ref)/max(1, |f_ref|) of a converged solve's objective to the reference's
# that counts as agreement. Interior-point and SQP backends solve the same problem to 1e-8;
# the PMP backends solve its log-barrier approximation (γ = 1e-4 on 8 bounds, 50 stages), and
# ADMM (OSQP) stops at a looser residual.
OBJECTIVE_AGREEMENT = {"default": 1e-6, "pmp-newton": 1e-3, "pmp-cgmres": 1e-3, "sqp-cvxpy-osqp": 1e-4}


# The real-time-iteration mode is compared for the native QP interfaces; through cvxpy it would
# add only the modelling layer's overhead, which the converged cvxpy runs already show.
RTI_BACKENDS = ("sqp-clarabel", "sqp-piqp")


# Left out of the default comparison and the benchmark suites (run them by name, e.g.
# `mompc compare --solvers sqp-cvxpy-osqp`): OSQP (ADMM) hits its iteration limit on these
# SQP subproblems and fails every closed-loop step (measured: 20 of 20, about 1 s per step).
NOT_BY_DEFAULT = {"sqp-cvxpy-osqp": "OSQP fails the SQP subproblems at its iteration limit"}


@dataclass(frozen=True)
class Configuration:
    label: str
    solver: str
    options: dict[str, Any] = field(default_factory=dict)
    closed_loop_only: bool = False  # a mode that only makes sense from the previous step's plan

    def make(self) -> Solver:
        return make_solver(self.solver, self.options)

    @property
    def objective_agreement(self) -> float:
        return OBJECTIVE_AGREEMENT.get(self.solver, OBJECTIVE_AGREEMENT["default"])


def _accepts(name: str, option: str) -> bool:
    module, _, _ = SOLVERS[name]
    return option in getattr(importlib.import_module(module), "OPTIONS", {})


def configurations(names: list[str] | None = None) -> list[Configuration]:
    """The named backends (default: every available one but NOT_BY_DEFAULT) with their defaults,
    plus the real-time-iteration mode of RTI_BACKENDS."""
    configs = []
    for name in names or [n for n in available_solvers() if n not in NOT_BY_DEFAULT]:
        configs.append(Configuration(name, name))
        if name in RTI_BACKENDS and _accepts(name, "mode"):
            configs.append(Configuration(f"{name}-rti", name, {"mode": "rti"}, closed_loop_only=True))
    return configs


def tight_options(name: str) -> dict[str, Any]:
    """The backend's options at the reference's tolerance, where it has a ``tol`` option."""
    return {"tol": REFERENCE_OPTIONS["tol"]} if _accepts(name, "tol") else {}


def reference() -> Solver:
    return make_solver(REFERENCE, REFERENCE_OPTIONS)
