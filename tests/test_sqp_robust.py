"""SQP off the paper's scenario: cold single solves at three kinds of states against IPOPT (tol 1e-10).

States: every built-in scenario at its initial state; each path type started 2 m off the path
(to its left) heading away from it (heading error π/2); a circle started at its centre. Each
is solved as WS (α from the logistic rule at the state), LO stage 1 and LO stage 2 (δ from
IPOPT's J1*, started from the backend's own stage-1 solution). A solve passes when it
succeeds and its objective is within the backend record's agreement_tol of IPOPT's, or it is
lower and a KKT point by bench/kkt.py (≤ 1e-6; for the barrier backends, whose stationarity
carries the barrier's bias, their agreement_tol). What still fails is marked xfail with the
reason measured.

Also the regressions of the causes found: the multipliers of the Riccati-modified QP, the
stall at the solution (the full-space reduced Hessian is indefinite at bang-bang solutions),
the first step out of the model's range (primal-infeasible QPs), the terminal sets (elastic
subproblems) and Clarabel's stale equilibration.
"""

from __future__ import annotations

import copy
from functools import lru_cache

import numpy as np
import pytest

from bench.kkt import kkt_report
from problems.build import build_problem
from problems.ocp import Guess, Scalarization
from problems.scenario import builtin_names, load_builtin, parse_scenario
from solvers import configuration, guarded_solve, make_solver
from tests.helpers import problem_for

TIGHT = {"tol": 1e-10}
STAGES = ("ws", "lo1", "lo2")
PATH_SCENARIO = {"sinusoid": "paper-ws", "line": "line-lo", "circle": "circle-ws", "figure8": "figure8-ws",
                 "waypoints": "waypoints-ws"}


def _offset(name: str):
    """The built-in scenario ``name`` started 2 m to the left of its path, heading away from it (error π/2)."""
    sc = load_builtin(name)
    pb = build_problem(sc)
    p, th = pb.path_point(sc.initial_s), pb.path_heading(sc.initial_s)
    x, y = p + 2.0 * np.array([-np.sin(th), np.cos(th)])
    return sc.with_(initial_state=(float(x), float(y), float(th + np.pi / 2), 0.0, 0.0, 0.0))


def robust_scenario(case: str):
    kind, name = case.split(":")
    if kind == "builtin":
        return load_builtin(name)
    if kind == "offset":
        return _offset(PATH_SCENARIO[name])
    sc = load_builtin("circle-ws")
    cx, cy = sc.path.center
    return sc.with_(initial_state=(cx, cy, 0.0, 0.0, 0.0, 0.0))


CASES = ([f"builtin:{n}" for n in builtin_names()] + [f"offset:{t}" for t in PATH_SCENARIO] + ["centre:circle"])


@lru_cache(maxsize=None)
def robust_reference(case: str) -> tuple:
    """(problem, z0, P, cold guess, {stage: (scalarisation, IPOPT's result)}) at the case's state."""
    sc = robust_scenario(case)
    pb = build_problem(sc)
    z0, P, cold = pb.start()
    ipopt = make_solver("ipopt", TIGHT)
    a = pb.logistic_alpha(pb.initial_xi())
    ws, lo1 = Scalarization((a, 1 - a)), Scalarization((1.0, 0.0))
    r_ws = guarded_solve(ipopt, pb.ocp, z0, P, ws, cold)
    r1 = guarded_solve(ipopt, pb.ocp, z0, P, lo1, cold)
    lo2 = Scalarization((0.0, 1.0), ((0, sc.lo_delta(float(r1.J[0]))),))
    r2 = guarded_solve(ipopt, pb.ocp, z0, P, lo2, Guess(r1.Z, r1.U))
    assert r_ws.success and r1.success and r2.success, case
    return pb, z0, P, cold, {"ws": (ws, r_ws), "lo1": (lo1, r1), "lo2": (lo2, r2)}


@lru_cache(maxsize=None)
def robust_run(case: str, backend: str) -> dict:
    """{stage: (result, relative objective gap to IPOPT, KKT residual)}: one solver, the three stages in turn."""
    pb, z0, P, cold, refs = robust_reference(case)
    options = dict(TIGHT) if backend.startswith("sqp") else {}
    if configuration(backend).backend.options.has("jit"):
        # Each case is a new problem structure: compiling it to C would cost seconds a case on an empty
        # cache (pmp-newton's default) and test the compiler; CasADi's VM runs the same functions.
        options["jit"] = False
    solver = make_solver(backend, options)
    out, own1 = {}, None
    for stage in STAGES:
        scal, ref = refs[stage]
        guess = cold
        if stage == "lo2":  # from the backend's own stage-1 solution (IPOPT's where that failed)
            first = own1 if own1 is not None and own1.success else refs["lo1"][1]
            guess = Guess(first.Z, first.U)
        r = guarded_solve(solver, pb.ocp, z0, P, scal, guess)
        if stage == "lo1":
            own1 = r
        rel = (r.objective - ref.objective) / max(1.0, abs(ref.objective))
        kkt = kkt_report(pb.ocp, z0, P, scal, r.U, r.nu if stage == "lo2" else None).worst if r.success else np.inf
        out[stage] = (r, rel, kkt)
    return out


def check_cold_solve(case: str, stage: str, backend: str) -> None:
    config = configuration(backend)
    pb = robust_reference(case)[0]
    if not config.backend.capabilities.state_bounds and np.any(np.isfinite(np.concatenate(pb.ocp.state_bounds()))):
        pytest.skip(f"{backend} takes no state bounds (its record's capabilities)")
    r, rel, kkt = robust_run(case, backend)[stage]
    tol = config.agreement_tol
    kkt_tol = tol if config.backend.approximate else 1e-6
    assert r.success, r.status
    assert rel <= tol, (r.status, rel)
    assert rel >= -tol or kkt <= kkt_tol, (rel, kkt)


def _xfail(reason: str):
    return pytest.mark.xfail(reason=reason, strict=False)


_LOCAL = ("another local minimum, {gap} above IPOPT's with KKT residual ≤ 1e-10 (IPOPT started there stays "
          "there): a different bang-bang pattern of the turn-around")
SQP_XFAIL = {
    ("offset:circle", "ws"): _LOCAL.format(gap="2.8e-4"),
    ("offset:circle", "lo1"): _LOCAL.format(gap="2.8e-4"),
    ("offset:circle", "lo2"): "started at its own stage-1 local minimum: +4.3e-3",
    ("offset:figure8", "ws"): _LOCAL.format(gap="3.2e-4"),
    ("offset:figure8", "lo1"): _LOCAL.format(gap="3.2e-4"),
    ("offset:figure8", "lo2"): "started at its own stage-1 local minimum: +9.3e-3",
    ("offset:waypoints", "ws"): _LOCAL.format(gap="1.8e-4"),
    ("offset:waypoints", "lo1"): _LOCAL.format(gap="1.8e-4"),
    # PIQP only: sqp-clarabel, which reached its iteration limit here, now converges (it passed as an unexpected success).
    ("builtin:authors-lo-section5", "lo2", "sqp-piqp"): (
        "J1 ≤ δ linearised from the stage-1 optimum (∇J1 ≈ 0): ν and λ grow about ×2 per iteration (ν 4e6 "
        "against IPOPT's 33) until the QP fails"),
}


@pytest.mark.parametrize("backend", ["sqp-clarabel", "sqp-piqp"])
@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("case", CASES)
def test_cold_solve_matches_ipopt(request, case, stage, backend):
    reason = SQP_XFAIL.get((case, stage)) or SQP_XFAIL.get((case, stage, backend))
    if reason:
        request.applymarker(_xfail(reason))
    check_cold_solve(case, stage, backend)


# -- the regressions of the causes ---------------------------------------------------------------------------

def _ws_problem(path: dict, state: list):
    pb = build_problem(parse_scenario({"path": path, "initial": {"state": state}}))
    z0, P, cold = pb.start()
    a = pb.logistic_alpha(pb.initial_xi())
    return pb, z0, P, cold, Scalarization((a, 1 - a))


STALLED = {  # cold solves that ended at max_iter with IPOPT's objective (to 1e-8) before the fixes
    "circle-centre": ({"type": "circle", "radius": 5.0}, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
    "line-offset": ({"type": "line", "origin": [0.0, 2.0], "heading": 0.0}, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
}


@pytest.mark.parametrize("qp", ["clarabel", "piqp"])
@pytest.mark.parametrize("name", list(STALLED))
def test_converges_at_ipopts_point_within_two_iterations(name, qp):
    """At IPOPT's primal solution without multipliers: converged after 2 iterations (it stalled at max_iter).

    Two causes: the Riccati-modified QP's multipliers were shifted by +P_k d_z,k instead of −P_k d_z,k,
    and at bang-bang solutions the full-space reduced Hessian is indefinite while the problem's is
    positive definite on the free directions, so the Hessian was mirrored at the solution (linear
    convergence): the active bounds now get curvature that leaves the QP's solution unchanged.
    """
    pb, z0, P, cold, ws = _ws_problem(*STALLED[name])
    ref = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    solver = make_solver(f"sqp-{qp}", TIGHT)
    r = solver.solve(pb.ocp, z0, P, ws, Guess(ref.Z, ref.U))
    assert r.status == "converged" and r.iterations <= 2, (r.status, r.iterations)
    # From the cold start: converged, with a fast tail (the radius-5 circle reaches another local minimum,
    # 1.1e-2 above IPOPT's, from the cold start: see the cold-solve matrix for the basins).
    cold_run = solver.solve(pb.ocp, z0, P, ws, cold)
    assert cold_run.status == "converged", cold_run.status
    kkt = [k for k, _ in solver.trace[-3:]]
    assert kkt[-1] <= 1e-10 and kkt[-2] <= 1e-4, kkt


def test_riccati_multipliers_are_the_unmodified_qps():
    """y − P_k d_z,k satisfies the KKT conditions of the QP with the exact (unmodified) Hessian blocks."""
    from solvers.sqp import loop
    from solvers.sqp.qp import QPData
    from tests.test_sqp import _qp_residual

    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    checked = []
    original = loop.Iteration._solve_subproblem

    def spy(self):
        modified = self.n_modified
        out = original(self)
        sol, Ps = out
        # Where the transformation alone made the blocks convex (no shift): the QP with the exact blocks, plus
        # the curvature on the active bounds (zero gradient where they hold), is what y − P_k d_z,k must solve.
        if Ps is not None and sol.success and self.n_modified == modified:
            pen, centre = self.active_pen
            N, nv = self.ev.H.shape[0], self.ev.H.shape[1]
            H = self.ev.H + np.einsum("ki,ij->kij", pen[: N * nv].reshape(N, nv), np.eye(nv))
            HN = self.ev.HN + np.diag(pen[N * nv:])
            raw = QPData(H=H, HN=HN, q=self.q - pen * centre, A=self.ev.A, B=self.ev.B, b=-self.ev.g.ravel(),
                         lb=None, ub=None)
            fixed = copy.copy(sol)
            fixed.y = self._multipliers_of(sol, Ps).ravel()
            checked.append(_qp_residual(self.qp_now.s, raw, fixed)[0])
        return out

    loop.Iteration._solve_subproblem = spy
    try:
        # The sparse form: the condensed one takes the recursion only where the reduced Hessian is not convex.
        make_solver("sqp-piqp", {"max_iter": 30, "qp_form": "sparse"}).solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)),
                                                                               cold)
    finally:
        loop.Iteration._solve_subproblem = original
    assert len(checked) >= 2 and max(checked) <= 1e-9, checked


# Random cold starts (velocity u ≠ 0) where the first full QP step, accepted by the filter from θ_0 ≈ 0 under
# IPOPT's θ_max = 1e4, took the yaw rate to 10-14 rad/s: RK4 at dt = 0.1 is unstable there, the next QP's
# feasible points are ~1e11 and both QP solvers answered primal infeasible (HiGHS: feasible).
INFEASIBLE_QP = [
    ({"type": "circle", "radius": 5.0}, [0.923196066410366, -0.41263950733556287, 2.307942804076842,
                                        0.44820267625025056, 0.0, 0.0]),
    ({"type": "line", "origin": [0.0, 2.0], "heading": 0.0}, [-2.364472579756053, 0.7989596762193467,
                                                              -0.7513164705442117, 0.5879409071143584, 0.0, 0.0]),
    ({"type": "figure8", "size": 3.0}, [2.976847140711767, -1.5407072141620373, -1.5276467576160273,
                                        -0.39021489141355103, 0.0, 0.0]),
]


@pytest.mark.parametrize("qp", ["clarabel", "piqp"])
@pytest.mark.parametrize("case", range(len(INFEASIBLE_QP)))
def test_ws_subproblems_stay_feasible_from_off_path_starts(case, qp):
    """No WS subproblem (input bounds only) reported infeasible; the iterates stay in the model's range."""
    from solvers.sqp import loop

    pb, z0, P, cold, ws = _ws_problem(*INFEASIBLE_QP[case])
    yaw = []
    original = loop.Iteration._evaluate

    def spy(self):
        yaw.append(float(np.max(np.abs(self.w[self.data.model.iz][:, 5]))))
        return original(self)

    solver = make_solver(f"sqp-{qp}")
    solver.capture = []
    loop.Iteration._evaluate = spy
    try:
        r = solver.solve(pb.ocp, z0, P, ws, cold)
    finally:
        loop.Iteration._evaluate = original
    assert all(sol.success for _, _, sol in solver.capture), [sol.status for _, _, sol in solver.capture]
    assert r.success, r.status
    assert max(yaw) < 5.0, max(yaw)  # |r| ≤ 5 rad/s: the model's range (problems/scenario.py)
    ref = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    assert r.objective <= ref.objective * (1 + 1e-2)


@pytest.mark.parametrize("qp", ["clarabel", "piqp"])
@pytest.mark.parametrize("name", ["paper-ws-terminal", "paper-lo-terminal"])
def test_terminal_set_solves_through_elastic_subproblems(name, qp):
    """z_N = 0 is out of the cold start's linearised reach (HiGHS: infeasible): elastic QPs, then plain ones."""
    pb = problem_for(name)
    z0, P, cold = pb.start()
    solver = make_solver(f"sqp-{qp}", TIGHT)
    solver.capture = []
    scal = Scalarization((0.5, 0.5))
    r = solver.solve(pb.ocp, z0, P, scal, cold)
    statuses = [sol.status for _, _, sol in solver.capture]
    assert any(s.startswith("elastic") for s in statuses[:3]), statuses[:3]
    assert r.success, r.status
    ref = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, scal, cold)
    assert abs(r.objective - ref.objective) <= 1e-6 * abs(ref.objective)
    lbN, ubN = pb.ocp.terminal_bounds
    fixed = lbN == ubN
    assert np.max(np.abs(r.Z[-1][fixed] - lbN[fixed])) <= 1e-8  # the terminal set holds
    assert np.max(np.abs(r.Z - pb.ocp.rollout(z0, r.U))) <= 1e-8


@pytest.mark.parametrize("name", ["paper-lo-terminal", "authors-lo-section5"])
def test_terminal_set_closed_loop_converges_where_the_reduced_hessian_is_nearly_singular(name):
    """LO stage 1 beside a terminal set: the reduced Hessian has a zero eigenvalue next to ones of 4e-5, and the
    inertia shift must stay below them (convexify.SHIFTS). From 1e-8 of the diagonal (2e-3) steps 1 and 2 ended
    at max_iter with the KKT residual falling 2 % per full step; from 1e-12 every step converges."""
    from bench.closed_loop import run_closed_loop

    table = run_closed_loop(problem_for(name), make_solver("sqp-piqp"), steps=3).table().iloc[:-1]
    assert table.success.all(), list(table.status)
    # (authors-lo-section5's first stage 2 starts at the stage-1 optimum and falls back to its plan: SQP_XFAIL)
    assert not any(s.startswith("stage 1:") for s in table.status), list(table.status)


def test_multipliers_of_a_nearly_degenerate_qp_stay_out_of_the_hessian():
    """authors-lo-section5's cold LO stage 1: the third iteration's QP has multipliers of 5e11 (a terminal set
    beside active bounds); taken into the Hessian, its diagonal went to 1e22 and every later QP to PIQP's
    iteration limit (qp_failed after 7 iterations). Above loop.MULTIPLIER_LIMIT times the elastic penalty the step moves w alone."""
    from solvers.sqp import loop

    pb, z0, P, cold, refs = robust_reference("builtin:authors-lo-section5")
    scal, ref = refs["lo1"]
    solver = make_solver("sqp-piqp", {**TIGHT, "jit": False})
    lam = []
    original = loop.Iteration._evaluate
    def evaluate(self):
        lam.append(float(np.max(np.abs(self.lam))))
        return original(self)
    loop.Iteration._evaluate = evaluate
    try:
        r = solver.solve(pb.ocp, z0, P, scal, cold)
    finally:
        loop.Iteration._evaluate = original
    assert r.success, r.status
    assert abs(r.objective - ref.objective) <= 1e-6 * abs(ref.objective)
    assert max(lam) < 1e9, max(lam)


def test_lo_stage2_refreshes_its_multipliers_after_a_failed_line_search():
    """authors-lo, steps 60-65: LO stage 2's first full step left J1 ≤ δ inactive (ν → 3e-7), the next Hessian had no
    ν ∇²J1 and no step length reduced J1's excess (line_search_failed on 6 steps). The QP's multipliers then
    rebuild the subproblem at the same iterate (loop.Iteration._refresh_multipliers)."""
    from bench.closed_loop import run_closed_loop

    table = run_closed_loop(problem_for("authors-lo"), make_solver("sqp-piqp"), steps=62).table().iloc[:-1]
    assert table.success.all(), [(k, s) for k, s in enumerate(table.status) if "failed" in s]


@pytest.mark.parametrize("name, horizon, before", [("paper-lo", 20, 18), ("authors-lo", 10, 13)])
def test_lo_stage2_keeps_its_multiplier_where_the_linearised_bound_says_nothing(name, horizon, before):
    """LO stage 2 from the stage-1 solution (∇J1 ≈ 0) with the stage-2 multiplier estimate: the first QP's ν is ~1e-8
    (its linearised bound inactive) and its full step leaves J1 at δ through J1's curvature. Taken, that ν took
    ν ∇²J1 out of the next Hessian (``before`` iterations, α down to 1e-3; at N = 40 max_iter on 9 of 60 closed-loop
    steps); kept (loop.BOUND_HOLD), the solve converges with full steps in at most half of them."""
    pb = problem_for(name, horizon=horizon)
    z0, P, cold = pb.start()
    ipopt = make_solver("ipopt", TIGHT)
    first = ipopt.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    lo2 = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(float(first.J[0]))),))
    ref = ipopt.solve(pb.ocp, z0, P, lo2, Guess(first.Z, first.U))
    solver = make_solver("sqp-piqp")
    r = solver.solve(pb.ocp, z0, P, lo2, Guess(first.Z, first.U, nu=ref.nu))
    assert r.success, r.status
    assert r.iterations <= before // 2, (r.iterations, solver.trace)
    assert abs(r.objective - ref.objective) <= 1e-8 * abs(ref.objective)


def test_lo_stage2_end_game_at_an_active_bound_converges():
    """line-lo, sqp-clarabel, step 88: at an active J1 ≤ δ with ν ~ 8e4 the QP's steps (|d| ~ 2.5e-8) moved φ by ν times
    J1's rounding (slopes of +8e-13 against φ's tolerance 4.7e-13) and raised J1 by its curvature; the filter cut them
    to α ~ 1e-5 and the solve ended at max_iter with KKT 7e-6. The second-order correction of the linearised bound
    (loop.Iteration._correction) and φ's tolerance for the bound's rounding (globalization.Filter.search) each clear it
    alone (692 and 694 SQP iterations over the 90 steps, 693 with both)."""
    from bench.closed_loop import run_closed_loop

    table = run_closed_loop(problem_for("line-lo"), make_solver("sqp-clarabel"), steps=90).table().iloc[:-1]
    assert table.success.all(), [(k, s) for k, s in enumerate(table.status) if not table.success[k]]


def test_cold_lo_stage2_leaves_an_infeasible_cone_for_the_linearised_bound():
    """paper-lo's solve study, step 20, LO stage 2 from the cold start (J1 − δ ≈ 1.8e5): the cone QP has no feasible
    point. Elastic on the cone, every iteration, steps cut to α ~ 0.03-0.25, max_iter at KKT ~30 (0 of the study's 9
    states); with the linearised bound it converges to IPOPT's solution, as with PIQP."""
    from bench.closed_loop import run_closed_loop

    pb = problem_for("paper-lo")
    xi, vs = run_closed_loop(pb, make_solver("ipopt"), steps=21).state(20)
    z0, P = pb.augment(xi, vs), pb.stage_parameters(xi[6])
    cold = pb.cold_start(z0, P)
    ipopt = make_solver("ipopt", TIGHT)
    first = ipopt.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    lo2 = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(float(first.J[0]))),))
    ref = ipopt.solve(pb.ocp, z0, P, lo2, cold)
    r = make_solver("sqp-clarabel").solve(pb.ocp, z0, P, lo2, cold)
    assert r.success, r.status
    assert abs(r.objective - ref.objective) <= 1e-8 * max(1.0, abs(ref.objective))


@pytest.mark.parametrize("qp", ["clarabel", "piqp"])
@pytest.mark.parametrize("form", ["condensed", "sparse"])
def test_a_solve_does_not_depend_on_the_solves_before_it(qp, form):
    """The QP solvers are set up afresh at each SQP solve: the same solve after others gives the same bits.
    (Updated in place across solves, Clarabel kept the equilibration of an earlier step's data: at paper-lo's step
    185 and authors-lo's step 83 its steps were cut to α ≈ 5e-10 until max_iter.)"""
    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    first = make_solver("ipopt").solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    lo2 = Scalarization((0.0, 1.0), ((0, 1.01 * float(first.J[0])),))
    guess = Guess(first.Z, first.U)
    solver = make_solver(f"sqp-{qp}", {"qp_form": form})
    a = solver.solve(pb.ocp, z0, P, lo2, guess)
    solver.solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    solver.solve(pb.ocp, z0 + 0.05, P, lo2, guess)
    b = solver.solve(pb.ocp, z0, P, lo2, guess)
    assert a.success, a.status
    assert a.iterations == b.iterations
    assert np.array_equal(a.U, b.U) and np.array_equal(a.nu, b.nu)


def test_elastic_qp_is_the_qp_where_that_is_feasible():
    """With a large μ the Sℓ1QP's solution is the feasible QP's (exact penalty), its slacks zero."""
    from solvers.sqp.qp.elastic import solve_elastic

    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    solver = make_solver("sqp-piqp", {"max_iter": 2})
    solver.capture = []
    solver.solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    s, data, sol = solver.capture[-1]
    el, slack = solve_elastic("piqp", s, data, 1e9, np.zeros(0), 1e-10, 500)
    assert el.success and slack <= 1e-8
    assert np.max(np.abs(el.d - sol.d)) <= 1e-6 * max(1.0, np.max(np.abs(sol.d)))


def test_clarabel_rebuilds_on_stale_equilibration():
    """Clarabel updated in place keeps its first data's equilibration: a subproblem it only AlmostSolves is
    solved again by a solver built on that data (N = 80 cold: AlmostSolved on every QP, KKT stalled at 2e-3)."""
    pb = problem_for("paper-ws", horizon=80)
    z0, P, cold = pb.start()
    solver = make_solver("sqp-clarabel", TIGHT)
    solver.capture = []
    r = solver.solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    assert r.status == "converged", r.status
    assert sum(sol.status == "AlmostSolved" for _, _, sol in solver.capture) <= 3


# 5 m from the sinusoid's start, at rest, heading along it (a generated 'initial' scenario of the standard test
# set): one full Gauss-Newton step predicts states out of the linearisation's reach, and without the rollout
# the defects grew to 1e227 in four steps, after which every RTI QP failed (196 of 200 steps).
FAR_START = (-3.5355339059327373, 3.5355339059327378, 0.7853981633974483, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("qp", ["clarabel", "piqp"])
def test_rti_from_far_off_the_path_rolls_its_plan_out_and_does_not_diverge(qp):
    from bench.closed_loop import run_closed_loop

    pb = problem_for("paper-ws", initial_state=FAR_START)
    t = run_closed_loop(pb, make_solver(f"sqp-{qp}-rti"), steps=40).table().iloc[:-1]
    assert t.success.all(), t.status[~t.success.astype(bool)].tolist()
    assert t.stat_rti_rollouts.sum() >= 1
    assert np.hypot(*(t[["x", "y"]].iloc[-1] - t[["x", "y"]].iloc[0])) > 1.0  # it moved toward the path


@pytest.mark.parametrize("name", ["paper-ws", "paper-lo", "authors-ws"])
def test_rti_rollout_leaves_the_paper_scenarios_alone(name):
    """On the scenarios RTI was built for, the defects stay below RTI_MAX_DEFECT: plain RTI, step for step."""
    from bench.closed_loop import run_closed_loop

    t = run_closed_loop(problem_for(name), make_solver("sqp-piqp-rti"), steps=40).table().iloc[:-1]
    assert t.success.all() and t.stat_rti_rollouts.sum() == 0


def test_rti_takes_the_elastic_step_where_its_qp_is_infeasible():
    """paper-lo's second LO stage 2 has no feasible linearised cone with Clarabel (measured: PrimalInfeasible)."""
    from bench.closed_loop import run_closed_loop

    t = run_closed_loop(problem_for("paper-lo"), make_solver("sqp-clarabel-rti"), steps=5).table().iloc[:-1]
    assert t.success.all(), t.status.tolist()
    assert t.stat_elastic_qps.sum() >= 1


def _failing(status: str):
    from solvers.sqp.qp.pattern import failed_solution

    return lambda s: failed_solution(s, status, 0.0)


def test_a_qp_called_infeasible_on_the_riccati_blocks_is_retried_mirrored_before_the_elastic_qp():
    """At paper-lo's LO stage-2 solution the transformed blocks' eigenvalues span 1e-8 to 7e10 and PIQP through
    cvxpy called the QP infeasible (native PIQP solves it in 14 iterations; 16 of 24 failed steps of the
    200-step closed loop): such a QP is solved again with mirrored blocks, not handed to the elastic mode."""
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    solver = make_solver("sqp-piqp")
    solver.solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)  # builds the QP solver
    qp = solver._qp(pb.ocp, solver._model(pb.ocp, ()), False, 0)  # the one the solve used (cached per OCP)
    calls, original = [], qp.solve

    def once_infeasible(data):
        calls.append(1)
        return _failing("PIQP_PRIMAL_INFEASIBLE")(qp.s) if len(calls) == 2 else original(data)

    qp.solve = once_infeasible
    r = solver.solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    assert r.success and r.stats["elastic_qps"] == 0, (r.status, r.stats["elastic_qps"])


@pytest.mark.parametrize("fail_below, expected", [(1e-7, "acceptable"), (np.inf, "qp_failed")])
def test_a_qp_failure_at_an_acceptable_iterate_ends_as_acceptable(fail_below, expected):
    """As IPOPT ends at an acceptable point it cannot leave: a failed QP where the KKT residual is already
    ≤ acceptable_tol (1e-6) returns that iterate as "acceptable"; elsewhere it is a failure."""
    from solvers.sqp import loop
    from solvers.sqp.qp.pattern import failed_solution

    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    original = loop.Iteration._solve_subproblem

    def failing(self):
        if self.kkt < fail_below:
            return failed_solution(self.qp.s, "injected", 0.0), None
        return original(self)

    loop.Iteration._solve_subproblem = failing
    try:
        r = make_solver("sqp-piqp").solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
    finally:
        loop.Iteration._solve_subproblem = original
    assert r.status.startswith(expected) and r.success == (expected == "acceptable"), r.status
    if r.success:
        assert 1e-8 < r.stats["kkt"] <= 1e-6


@pytest.mark.parametrize("qp", ["clarabel", "piqp"])
def test_an_unreachable_terminal_set_ends_as_locally_infeasible(qp):
    """paper-lo-terminal started 2 m off the path: its terminal set is out of reach within the horizon (IPOPT:
    Infeasible_Problem_Detected). The elastic QPs' predicted violation settles at the violation θ ≈ 1.6, and the
    SQP says so instead of reporting a failed line search."""
    pb = build_problem(_offset("paper-lo-terminal"))
    z0, P, cold = pb.start()
    stage1 = Scalarization((1.0, 0.0))
    ref = make_solver("ipopt").solve(pb.ocp, z0, P, stage1, cold)
    assert ref.status == "Infeasible_Problem_Detected", ref.status
    r = make_solver(f"sqp-{qp}").solve(pb.ocp, z0, P, stage1, cold)
    assert not r.success and r.status.startswith("locally_infeasible"), r.status
    assert r.iterations <= 20


def test_a_line_search_stuck_on_nearly_flat_directions_takes_the_proximal_step():
    """authors-lo-section5 at N = 20: the reduced Hessian has 10 eigenvalues of 2e-11 … 1e-10 beside a largest diagonal
    entry of 2e5. The stage-1 solve recorded at step 30 of its closed loop without the proximal retry (data file:
    the state, the stage data and the warm start the controller passed) ran to max_iter there, its line search cut
    to α ≤ 1e-5; the QP again with σ = 1e-8 · max|diag H| gives a step the filter takes, and it converges to IPOPT's."""
    from pathlib import Path

    rec = np.load(Path(__file__).parent / "data" / "authors_lo_section5_n20_stage1.npz")
    pb = build_problem(load_builtin("authors-lo-section5").with_(horizon=20))
    guess = Guess(rec["Z"], rec["U"], rec["lam_dyn"], rec["lam_u"], rec["lam_z"])
    stage1 = Scalarization(tuple(rec["weights"]))
    args = (pb.ocp, rec["x0"], rec["P"], stage1, guess)
    without = make_solver("sqp-piqp", {"proximal": 0.0}).solve(*args)
    assert not without.success and without.stats["proximal_qps"] == 0, without.status
    r = make_solver("sqp-piqp").solve(*args)
    assert r.success and r.stats["proximal_qps"] >= 1, (r.status, r.stats["proximal_qps"])
    ref = make_solver("ipopt", TIGHT).solve(*args)
    assert ref.success
    assert abs(r.objective - ref.objective) <= 1e-8 * abs(ref.objective)


def test_a_riccati_transformation_beyond_double_precision_is_not_used():
    """paper-ws at N = 80 from the cold start: the recursion's P_k reach 1.5e22 × the Hessian's diagonal, blocks
    whose terms cancel beyond double precision. Clarabel through cvxpy called that QP "optimal" (native Clarabel:
    NumericalError) and the solve ended at max_iter; with such blocks mirrored instead it converges to IPOPT's."""
    pb = build_problem(load_builtin("paper-ws").with_(horizon=80))
    z0, P, cold = pb.start()
    a = pb.logistic_alpha(pb.initial_xi())
    ws = Scalarization((a, 1 - a))
    r = make_solver("sqp-cvxpy-clarabel").solve(pb.ocp, z0, P, ws, cold)
    assert r.success, r.status
    ref = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    assert abs(r.objective - ref.objective) <= 1e-8 * abs(ref.objective)
