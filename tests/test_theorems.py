"""The Theorem 2/3 monotonicity checks: they pass a non-increasing sequence and catch an injected increase."""

import numpy as np

from bench.closed_loop import ClosedLoopLog
from bench.metrics import MONOTONE_RTOL, monotonicity
from bench.theorems import theorem2_check, theorem3_check
from tests.helpers import problem_for


def test_non_increasing_sequence_passes():
    rep = monotonicity([10.0, 8.0, 8.0, 5.0, 1e-3, 0.0])
    assert rep.holds and rep.violations == 0 and rep.largest_increase == 0.0 and rep.first_violation is None


def test_injected_increase_is_counted_with_its_size():
    J = np.linspace(100.0, 1.0, 50)
    J[20] = J[19] + 0.5  # one increase
    rep = monotonicity(J)
    assert not rep.holds and rep.violations == 1 and rep.first_violation == 20
    assert np.isclose(rep.largest_increase, 0.5) and np.isclose(rep.largest_relative_increase, 0.5 / J[19])


def test_tolerance_is_relative_to_max_one_and_J():
    big = [1e6, 1e6 * (1 + 0.5 * MONOTONE_RTOL)]  # within tolerance: not a violation
    assert monotonicity(big).holds and monotonicity(big).largest_increase > 0
    assert not monotonicity([1e6, 1e6 * (1 + 2 * MONOTONE_RTOL)]).holds
    assert monotonicity([1e-9, 1e-9 + 0.5 * MONOTONE_RTOL]).holds  # below 1: an absolute tolerance
    assert not monotonicity([1e-9, 1e-9 + 2 * MONOTONE_RTOL]).holds


def test_failed_steps_are_skipped_and_counted():
    rep = monotonicity([5.0, np.nan, 6.0, 4.0])
    assert rep.skipped == 1 and rep.violations == 1 and rep.first_violation == 2


def _log(pb, J1, J2, alpha=None):
    xi = pb.initial_xi()
    state = dict(zip(("x", "y", "psi", "u", "v", "r", "s", "sdot"), xi))
    rows = [{**state, "J1": a, "J2": b, "alpha": None if alpha is None else alpha[k], "J1_star": a,
             "success": True} for k, (a, b) in enumerate(zip(J1, J2))]
    return ClosedLoopLog(pb, "none", rows + [dict(state)])


def test_theorem_checks_on_logs():
    lo = problem_for("paper-lo-terminal")
    rep = theorem3_check(_log(lo, [3.0, 2.0, 2.5, 1.0], [0, 0, 0, 0]))
    assert rep["J1"]["violations"] == 1 and rep["J1_star"]["violations"] == 1
    assert np.isclose(rep["error_final"], np.linalg.norm(lo.error_state(lo.initial_xi())))
    ws = problem_for("paper-ws-terminal")
    # J_W = α J1 + (1 − α) J2: 2, 1.5, 1.75 (an increase), 1.
    rep = theorem2_check(_log(ws, [2.0, 1.0, 1.0, 1.0], [2.0, 2.0, 2.5, 1.0], alpha=[0.5, 0.5, 0.5, 0.5]))
    assert rep["J_W"]["violations"] == 1 and np.isclose(rep["J_W"]["largest_increase"], 0.25)
    assert theorem2_check(_log(ws, [2.0, 1.0], [2.0, 1.0], alpha=[0.5, 0.5]))["J_W"]["holds"]
