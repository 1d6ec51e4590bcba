"""PMP off the paper's scenario: the cold-solve matrix of tests/test_sqp_robust.py for pmp-newton, the causes.

pmp-newton passes a solve when its objective is within its record's agreement_tol (1e-3, the
barrier's bias) of IPOPT's at tol 1e-10, or lower at a point whose KKT residual by bench/kkt.py
is within that tolerance. State bounds are log-barriers, terminal sets an augmented Lagrangian
(solvers.pmp.states); the terminal scenarios' nine solves measured within 9.4e-8 of IPOPT.

The causes: Newton's diagonal shift scaled by the largest diagonal entry (the barrier's γ/gap²)
made it a steepest descent that stalled (the Newton step is now the Riccati recursion's, exact or
Gauss-Newton: tests/test_pmp_riccati.py); the augmented Lagrangian's merit lost its last digits to
cancellation once ν is large (LO closed loops); C/GMRES drifted while reporting success.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from problems.ocp import Guess, Scalarization
from solvers import make_solver
from solvers.pmp import Theta
from solvers.pmp.solver import CONTINUATION_STATIONARITY
from tests.helpers import problem_for
from tests.test_sqp_robust import CASES, STAGES, _xfail, check_cold_solve

_LOCAL = "another KKT point (residual ≤ 2e-7 by bench/kkt.py), {gap} above IPOPT's"
PMP_XFAIL = {
    ("builtin:waypoints-ws", "ws"): _LOCAL.format(gap="9.9e-2") + " (Newton with a dense shifted Hessian reached IPOPT's)",
    ("offset:line", "ws"): _LOCAL.format(gap="1.6e-3"),
    ("offset:line", "lo1"): _LOCAL.format(gap="1.6e-3"),
    ("offset:line", "lo2"): "started at its own stage-1 local minimum: +1.4e-2",
    ("offset:sinusoid", "ws"): _LOCAL.format(gap="5.1e-3"),
    ("offset:sinusoid", "lo1"): _LOCAL.format(gap="5.1e-3"),
    ("offset:figure8", "ws"): _LOCAL.format(gap="5.1e-3"),
    ("offset:figure8", "lo1"): _LOCAL.format(gap="5.1e-3"),
    ("offset:waypoints", "ws"): _LOCAL.format(gap="5.1e-3"),
    ("offset:waypoints", "lo1"): _LOCAL.format(gap="5.1e-3"),
}


@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("case", CASES)
def test_newton_cold_solve_matches_ipopt(request, case, stage):
    reason = PMP_XFAIL.get((case, stage))
    if reason:
        request.applymarker(_xfail(reason))
    check_cold_solve(case, stage, "pmp-newton")


def test_newton_no_longer_stalls_on_the_figure_eight():
    pb = problem_for("figure8-ws")
    z0, P, cold = pb.start()
    scal = Scalarization((0.5, 0.5))
    r = make_solver("pmp-newton").solve(pb.ocp, z0, P, scal, cold)
    ref = make_solver("ipopt", {"tol": 1e-10}).solve(pb.ocp, z0, P, scal, cold)
    assert r.success, r.status
    assert abs(r.objective - ref.objective) <= 1e-6 * ref.objective
    assert r.iterations <= 100


def test_augmented_lagrangian_merit_keeps_its_digits_at_large_multipliers():
    """Φ's AL term at ν = 3e4 equals ν g + ρ g²/2 to the rounding of g (ν·ulp(J1) ~ 5e-7).

    Written (mult² − ν²)/(2ρ) it was the difference of two ν²/(2ρ)-sized numbers: 6e-6 off at ρ = 1e-2 (more
    than the decrease a Newton step predicts near the LO solutions of the closed loop), 0.6 at ρ = 1e-4 here.
    """
    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    fun = make_solver("pmp-newton")._functions(pb.ocp, (0,))
    U = fun.push_inside(cold.U.T)
    c = np.array([0.0, 1.0])
    J1 = fun.objectives(U, Theta(z0, P.T, c, np.zeros(1)))[0]
    delta = np.array([J1 - 1e-3])

    def phi(nu: float, rho: float) -> float:
        th = Theta(z0, P.T, c, delta)
        th.nu, th.rho = np.array([nu]), rho
        return fun.residual(U, th, 1e-4)[1]

    g = J1 - delta[0]
    rho = 1e-4
    assert abs((phi(3e4, rho) - phi(0.0, rho)) - 3e4 * g) <= 1e-5


def test_lo_closed_loop_steps_do_not_fail():
    """paper-lo: 13 % of pmp-newton's LO steps ended 'line search failed' (stage 2, ν ~ 1e4) before the fix."""
    log = run_closed_loop(problem_for("paper-lo"), make_solver("pmp-newton"), steps=60)
    failed = [r["status"] for r in log.rows[:-1] if not r["success"]]
    assert not failed, failed


def test_cgmres_reports_drift_and_restarts():
    """paper-lo: C/GMRES's stage 1 drifted (x 1.99 against 0.57 at step 30) while reporting success.

    A continuation step with ‖H_ω‖∞ > CONTINUATION_STATIONARITY · max(1, ‖∇f‖∞ at the start of the Newton
    solve that began the continuation) is a failure with a status saying so where no Newton correction is
    allowed (``corrections = 0``), and the next step starts over with Newton; the trajectory stays with the
    converged backends'. With the default corrections the same steps are corrected within the step.
    """
    pb = problem_for("paper-lo")
    cg = run_closed_loop(pb, make_solver("pmp-cgmres", {"corrections": 0}), steps=40)
    newton = run_closed_loop(pb, make_solver("pmp-newton"), steps=40)
    drift = [r for r in cg.rows[:-1] if not r["success"]]
    assert drift and all("continuation drift" in r["status"] for r in drift), [r["status"] for r in drift]
    assert len(drift) <= 4
    assert abs(cg.column("x")[30] - newton.column("x")[30]) <= 0.05
    corrected = run_closed_loop(pb, make_solver("pmp-cgmres"), steps=40)
    assert all(r["success"] for r in corrected.rows[:-1])
    assert abs(corrected.column("x")[30] - newton.column("x")[30]) <= 0.05


def test_cgmres_drift_rule_flags_a_continuation_off_its_solution():
    """The rule on one update: from the shifted solution a success; from inputs far off it, drift reported."""
    pb = problem_for("paper-ws")
    solver = make_solver("pmp-cgmres")
    z0, P, cold = pb.start()
    scal = Scalarization((0.5, 0.5))
    first = solver.solve(pb.ocp, z0, P, scal, cold)
    assert first.success
    r = solver.solve(pb.ocp, z0, P, scal, first.as_guess())
    assert r.success and r.status == "continuation step"
    far = first.as_guess()
    U = np.clip(-far.U, pb.ocp.lbu + 1e-2, pb.ocp.ubu - 1e-2)  # forces reversed: far from stationary
    bad = solver.solve(pb.ocp, z0, P, scal, Guess(far.Z, U, far.lam_dyn, far.lam_u, far.lam_z, far.nu))
    assert not bad.success and bad.status.startswith("continuation drift"), bad.status
    assert bad.stats["stationarity"] > CONTINUATION_STATIONARITY
    # Nothing was kept after the drift: the next call runs Newton to convergence.
    again = solver.solve(pb.ocp, z0, P, scal, first.as_guess())
    assert again.success and again.status == "converged", again.status
