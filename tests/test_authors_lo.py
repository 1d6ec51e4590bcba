"""The authors' LO as a scenario (problems/scenarios/authors-lo-section5.toml): the code's convergence.

Measured on the authors' code (outside the project): the path error falls from 0.5 m to about
1e-3 m within about 1 s and the surge settles at about 1.0 m/s. The run here is 10 s (100 steps,
the length of the code's own run) instead of the scenario's 20 s, to keep the test short.
"""

import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from problems.error_dynamics import NE
from solvers import make_solver
from tests.helpers import problem_for

DURATION = 10.0


class _Recording:
    """A solver that records, for every successful solve, the terminal error ξ̃_N of its inputs rolled out."""

    def __init__(self, inner, ocp):
        self.inner, self.ocp, self.name = inner, ocp, inner.name
        self.terminal = []

    def solve(self, ocp, x0, P, scal, guess):
        r = self.inner.solve(ocp, x0, P, scal, guess)
        if r.success:
            self.terminal.append(float(np.max(np.abs(self.ocp.rollout(x0, r.U)[-1, :NE]))))
        return r


@pytest.fixture(scope="module")
def run():
    pb = problem_for("authors-lo-section5", duration=DURATION)
    solver = _Recording(make_solver("ipopt"), pb.ocp)
    return pb, run_closed_loop(pb, solver), solver


def test_scenario_is_the_authors_lo(run):
    pb, _, _ = run
    sc = pb.scenario
    c = sc.conventions
    assert (sc.coordinates, sc.terminal, sc.epsilon_rule, sc.formulation) == ("error", "origin", "theorem3", "lo")
    assert (c.integrator, c.stage_range, c.path_dynamics, c.feedforward) == ("euler", "1..N", "second-order", "code")
    assert sc.dt == 0.1 and c.vs_min == 0.0 and sc.Q_eps == (0.1,) * 6
    assert (sc.epsilon_max, sc.epsilon_offset) == (15.0, 5.0)
    assert np.all(pb.ocp.lbx[7] == 0.0) and np.all(pb.ocp.terminal_bounds[1][:NE] == 0.0)


def test_authors_lo_converges_like_the_code(run):
    pb, log, solver = run
    assert all(r["success"] for r in log.rows[:-1]), {r["status"] for r in log.rows[:-1]}
    t, e, u = log.column("t"), log.path_errors(), log.column("u")
    assert e[0] == pytest.approx(0.5)
    assert np.max(e[t >= 2.0]) < 5e-3  # path error below 5 mm from 2 s on
    assert abs(np.mean(u[t >= t[-1] - 5.0]) - pb.scenario.u_ref) < 0.05  # surge over the last 5 s
    # The terminal equality ξ̃_N = 0 of every solve, on the inputs rolled out through the OCP's dynamics.
    assert len(solver.terminal) >= 2 * (len(log.rows) - 1) - 2 and max(solver.terminal) < 1e-6
    # Theorem 3's ε with the code's clamp and offset: ε = max(0, min(ε_raw, 15) + 5) after the first step.
    raw, eps = log.column("ctrl_epsilon_raw")[1:-1], log.column("ctrl_epsilon")[1:-1]
    np.testing.assert_allclose(eps, np.maximum(0.0, np.minimum(raw, 15.0) + 5.0), rtol=1e-9, atol=1e-9)
