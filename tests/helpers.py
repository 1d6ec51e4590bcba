"""Shared test helpers: the built-in scenarios, compiled; a small OCP for the PMP backends."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np

from problems.build import build_problem
from problems.ocp import OCP, Objective
from problems.scenario import load_builtin

SCENARIOS = Path(str(resources.files("problems") / "scenarios"))  # the built-in scenario files


def problem_for(name: str, **changes):
    """The compiled problem of the built-in scenario ``name``, with Scenario fields changed."""
    scenario = load_builtin(name)
    return build_problem(scenario.with_(**changes) if changes else scenario)


def toy_ocp(N: int, state_bounds: bool = False) -> OCP:
    """Two states, two inputs (one bounded on both sides, one above only), two objectives; with ``state_bounds``,
    bounds on the second state and a terminal equality on it."""
    z, u, p = ca.SX.sym("z", 2), ca.SX.sym("u", 2), ca.SX.sym("p", 1)
    nxt = ca.vertcat(z[0] + 0.2 * z[1] + 0.05 * ca.sin(u[1]), z[1] + 0.2 * (u[0] - ca.sin(z[0])) + 0.1 * z[1] * u[1])
    track = Objective("track", ca.Function("r", [z, u, p], [ca.vertcat(z[0] - p[0], z[1])]),
                      np.column_stack([np.linspace(1.0, 2.0, N), np.full(N, 0.3)]),
                      ca.Function("rN", [z, p], [ca.vertcat(z[0] - p[0], z[1])]), np.array([5.0, 1.0]))
    effort = Objective("effort", ca.Function("r", [z, u, p], [ca.vertcat(u, u[0] * z[1])]),
                       np.column_stack([np.full(N, 0.1), np.linspace(0.2, 0.05, N), np.full(N, 0.01)]),
                       ca.Function("rN", [z, p], [z[1]]), np.array([0.5]))
    inf = np.full(2, np.inf)
    lbx, ubx = (np.array([-np.inf, -0.4]), np.array([np.inf, 0.6])) if state_bounds else (-inf, inf)
    terminal = dict(lbx_N=np.array([-np.inf, 0.0]), ubx_N=np.array([np.inf, 0.0])) if state_bounds else {}
    return OCP(N=N, dynamics=ca.Function("F", [z, u], [nxt]), objectives=(track, effort),
               lbu=np.array([-1.0, -np.inf]), ubu=np.array([1.0, 0.8]), lbx=lbx, ubx=ubx, np_stage=1,
               state_names=("a", "b"), input_names=("f", "g"), **terminal)
