"""The condensed subproblem (solvers/sqp/qp/condensed.py) is the sparse one in the input steps alone."""

import numpy as np
import pytest

from problems.ocp import Guess, Scalarization
from solvers import make_solver
from solvers.sqp.qp import make_qp
from solvers.sqp.qp.condensed import Condensing
from tests.helpers import problem_for


@pytest.fixture(scope="module")
def subproblems():
    """Sparse subproblems of the first SQP iterations: paper-ws WS, paper-lo stage 2 with its J1 ≤ δ row,
    and paper-ws-terminal's WS (the terminal set z_N = z̄: fixed state rows)."""
    out = {}
    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    a = pb.logistic_alpha(z0[:7])
    r1 = make_solver("ipopt", {"tol": 1e-10}).solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    lo = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(r1.J[0])),))
    for which, scal, guess in (("ws", Scalarization((a, 1 - a)), cold), ("lo", lo, Guess(r1.Z, r1.U))):
        solver = make_solver("sqp-piqp", {"max_iter": 4, "qp_tol": 1e-10, "qp_form": "sparse"})
        solver.capture = []
        solver.solve(pb.ocp, z0, P, scal, guess)
        out[which] = [(s, data, sol) for s, data, sol in solver.capture if not sol.status.startswith("elastic")]
        assert len(out[which]) >= 3
    pb = problem_for("paper-ws-terminal")
    z0, P, cold = pb.start()
    a = pb.logistic_alpha(z0[:7])
    solver = make_solver("sqp-piqp", {"max_iter": 4, "qp_tol": 1e-10, "qp_form": "sparse"})
    solver.capture = []
    solver.solve(pb.ocp, z0, P, Scalarization((a, 1 - a)), cold)
    out["terminal"] = [(s, data, sol) for s, data, sol in solver.capture if not sol.status.startswith("elastic")]
    assert out["terminal"] and out["terminal"][0][0].fixed
    return out


def _kkt_solve(H, q, Aeq, beq):
    """The solution and multipliers of min ½xᵀHx + qᵀx s.t. Aeq x = beq (Lagrangian + μᵀ(Aeq x − beq))."""
    n, m = len(q), len(beq)
    K = np.block([[H, Aeq.T], [Aeq, np.zeros((m, m))]])
    sol = np.linalg.solve(K, np.concatenate([-q, beq]))
    return sol[:n], sol[n:]


def _active(s, sol):
    """The bounds and objective-bound rows the sparse solution holds active (clear multipliers; fixed ones always)."""
    tol = 1e-6 * max(1.0, np.max(np.abs(sol.lam_b)))
    up, lo = sol.lam_b > tol, sol.lam_b < -tol
    fixed = np.zeros(s.n, bool)
    fixed[list(s.fixed)] = True
    up |= fixed & ~lo
    return up, lo, sol.nu > 1e-6 * max(1.0, np.max(sol.nu, initial=0.0))


def _sparse_exact(s, data, up, lo, rows):
    """d, y, λ_b of the sparse QP with its active set as equalities, by one dense KKT solve."""
    n, nv, nx, N = s.n, s.nv, s.nx, s.N
    H = np.zeros((n, n))
    for k in range(N):
        H[k * nv : (k + 1) * nv, k * nv : (k + 1) * nv] = data.H[k]
    H[N * nv :, N * nv :] = data.HN
    E = np.zeros((s.n_eq, n))  # dynamics rows, the sign convention of the QP: Lagrangian + yᵀ(E d − b)
    E[:nx, :nx] = np.eye(nx)
    for k in range(N):
        E[(k + 1) * nx : (k + 2) * nx, k * nv : k * nv + nx] = -data.A[k]
        E[(k + 1) * nx : (k + 2) * nx, k * nv + nx : (k + 1) * nv] = -data.B[k]
        E[(k + 1) * nx : (k + 2) * nx, (k + 1) * nv : (k + 1) * nv + nx] = np.eye(nx)
    act = np.nonzero(up | lo)[0]
    rows_A = [E, np.eye(n)[act]] + ([data.lin_g[rows]] if data.lin_g is not None else [])
    rhs = [data.b, np.where(up, data.ub, data.lb)[act]] + ([data.lin_h[rows]] if data.lin_g is not None else [])
    d, mult = _kkt_solve(H, data.q, np.vstack(rows_A), np.concatenate(rhs))
    lam_b = np.zeros(n)
    lam_b[act] = mult[s.n_eq : s.n_eq + len(act)]
    return d, mult[: s.n_eq], lam_b, mult[s.n_eq + len(act) :]


@pytest.mark.parametrize("which", ["ws", "lo"])  # terminal: z_N = z̄ beside active inputs is rank deficient
def test_condensed_and_sparse_give_the_same_step_on_the_same_active_set(subproblems, which):
    """With the active set of the sparse solution fixed, both forms solved exactly: the same d, y, λ_b, ν to 1e-9.

    This checks the condensing (T, t, Tᵀ H T, the state and objective-bound rows) and the recovery of
    the sparse QP's multipliers apart from the interior point's accuracy.
    """
    for s, data, sol in subproblems[which]:
        up, lo, rows = _active(s, sol)
        d_s, y_s, lam_s, nu_s = _sparse_exact(s, data, up, lo, rows)
        cond = Condensing(s)
        c = cond.condense(data)
        nU = cond.nU
        Hc = np.triu(c["H"]) + np.triu(c["H"], 1).T  # the solvers read the upper triangle
        act_u = np.nonzero((up | lo)[cond.iu])[0]
        act_z = np.nonzero((up | lo)[cond.iz[cond.rows]])[0]  # the state rows held (the fixed ones among them)
        assert cond.n_fixed == len(s.fixed) and set(act_z) >= set(range(cond.n_fixed))
        rows_A = [np.eye(nU)[act_u], c["G"][act_z]]
        rhs = [np.where(up[cond.iu], c["xu"], c["xl"])[act_u],
               np.where(up[cond.iz[cond.rows]], c["gu"], c["gl"])[act_z]]
        if data.lin_g is not None:
            rows_A.append(c["lin_G"][rows])
            rhs.append(c["lin_h"][rows])
        du, mult = _kkt_solve(Hc, c["q"], np.vstack(rows_A), np.concatenate(rhs))
        lam_u = np.zeros(nU)
        lam_u[act_u] = mult[: len(act_u)]
        lam_rows = np.zeros(len(cond.rows))
        lam_rows[act_z] = mult[len(act_u) : len(act_u) + len(act_z)]
        nu = np.zeros(len(sol.nu))
        nu[np.nonzero(rows)[0]] = mult[len(act_u) + len(act_z) :]
        d_c, y_c, lam_c = cond.expand(data, du, lam_u, lam_rows, nu)
        scale = max(1.0, np.max(np.abs(d_s)))
        assert np.max(np.abs(d_c - d_s)) <= 1e-9 * scale
        assert np.max(np.abs(y_c - y_s)) <= 1e-9 * max(1.0, np.max(np.abs(y_s)))
        assert np.max(np.abs(lam_c - lam_s)) <= 1e-9 * max(1.0, np.max(np.abs(lam_s)))
        np.testing.assert_allclose(nu[rows], nu_s, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("kind", ["piqp", "clarabel"])
@pytest.mark.parametrize("which", ["ws", "lo", "terminal"])
def test_condensed_solvers_solve_the_sparse_qp(subproblems, which, kind):
    """PIQP's dense interface and Clarabel on the condensed QP: the sparse solver's step and multipliers.

    To the interior points' accuracy on these ill-conditioned subproblems (the exact comparison is the
    test above): steps agree to 1e-6 relative (measured ≤ 5e-7), ν to 1e-6.
    """
    solved = 0
    for s, data, sol in subproblems[which]:
        cond = make_qp(kind, s, 1e-10, 500, "condensed")
        ref = sol if kind == "piqp" else make_qp(kind, s, 1e-10, 500, "sparse").solve(data)
        c = cond.solve(data)
        assert cond._sparse is None  # solved in the condensed form, not by the sparse retry
        if not ref.success and "INFEASIBLE" in ref.status.upper():  # the terminal set out of the linearised reach
            assert not c.success and "INFEASIBLE" in c.status.upper(), c.status
            continue
        assert c.success and ref.success, (c.status, ref.status)
        solved += 1
        scale = max(1.0, np.max(np.abs(ref.d)))
        assert np.max(np.abs(c.d - ref.d)) <= 1e-6 * scale
        assert np.max(np.abs(c.y - ref.y)) <= 1e-6 * max(1.0, np.max(np.abs(ref.y)))
        np.testing.assert_allclose(c.nu, ref.nu, rtol=1e-6, atol=1e-9)
    assert solved >= 1


def test_condensed_form_is_the_default_at_short_horizons_and_matches_sparse():
    """qp_form auto: condensed at N = 10; a full SQP solve gives the sparse form's solution."""
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    a = pb.logistic_alpha(z0[:7])
    ws = Scalarization((a, 1 - a))
    runs = {}
    for form in ("auto", "condensed", "sparse"):
        solver = make_solver("sqp-piqp", {"tol": 1e-10, "qp_form": form})
        runs[form] = solver.solve(pb.ocp, z0, P, ws, cold), solver
    qp_auto = runs["auto"][1]._qp(pb.ocp, runs["auto"][1]._model(pb.ocp, ()), False, 0)
    assert type(qp_auto).__name__ == "CondensedPiqpQP"
    for form in ("auto", "condensed", "sparse"):
        assert runs[form][0].success, runs[form][0].status
    U = runs["sparse"][0].U
    assert np.max(np.abs(runs["condensed"][0].U - U)) <= 1e-6 * max(1.0, np.max(np.abs(U)))


def test_condensed_form_needs_a_condensing_solver():
    from problems.errors import ScenarioError

    with pytest.raises(ScenarioError, match="qp_form"):
        make_solver("sqp-cvxpy-piqp", {"qp_form": "condensed"})


def _iteration(solver, pb, z0, P, scal, guess):
    """An SQP solve's iteration object at its start (as SQPSolver._solve sets it up), with its QP solver."""
    from solvers.sqp.loop import Iteration
    from solvers.sqp.model import SolveData

    bounded = tuple(j for j, _ in scal.bounds)
    model = solver._model(pb.ocp, ())
    qp = solver._qp(pb.ocp, model, False, len(bounded))
    qp.reset()
    data = SolveData(model, z0, P, np.asarray(scal.weights, float), bounded,
                     np.array([d for _, d in scal.bounds], float))
    return Iteration(solver.options, True, data, qp, qp, (), guess, None, [], solver.qp_kind), qp


def _start(which: str):
    """(problem, z0, P, scalarization, guess): paper-lo's cold WS solve, or its LO stage 2 from IPOPT's stage 1."""
    pb = problem_for("paper-lo")
    z0, P, cold = pb.start()
    if which == "ws":
        a = pb.logistic_alpha(z0[:7])
        return pb, z0, P, Scalarization((a, 1 - a)), cold
    r1 = make_solver("ipopt", {"tol": 1e-10}).solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    return pb, z0, P, Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(r1.J[0])),)), Guess(r1.Z, r1.U)


@pytest.mark.parametrize("kind", ["piqp", "clarabel"])
@pytest.mark.parametrize("which", ["ws", "lo"])
def test_reduced_qp_is_the_riccati_convexified_one(kind, which):
    """The condensed QP without the Riccati recursion (Iteration._solve_reduced) is the QP the recursion convexifies:
    the same step, and the same multipliers once the recursion's are corrected by −P_k d_z,k, up to the QP
    tolerance (1e-10).

    At the first iterates of paper-lo's cold WS solve and of its LO stage 2 (linearised J1 ≤ δ), wherever the
    reduced Hessian is positive definite; the loop's own steps in between, so that both see its iterates.
    """
    pb, z0, P, scal, guess = _start(which)
    solver = make_solver(f"sqp-{kind}", {"qp_tol": 1e-10, "qp_form": "condensed", "objective_bound": "linear"})
    run, qp = _iteration(solver, pb, z0, P, scal, guess)
    compared = 0
    for _ in range(6):
        assert not run._evaluate()
        run.q = run.data.c @ run.ev.G
        reduced = run._solve_reduced(qp)
        qp_data, Ps, modified = run._assemble(-run.ev.g)  # the convexified QP (the active bounds' curvature too)
        ref = qp.solve(qp_data)
        assert ref.success, ref.status
        if reduced is not None and Ps is not None and not modified:
            compared += 1
            np.testing.assert_allclose(reduced.d, ref.d, rtol=0, atol=1e-8 * max(1.0, np.max(np.abs(ref.d))))
            y = run._multipliers_of(ref, Ps).ravel()
            np.testing.assert_allclose(reduced.y, y, rtol=0, atol=1e-7 * max(1.0, np.max(np.abs(y))))
            np.testing.assert_allclose(reduced.lam_b, ref.lam_b, rtol=0,
                                       atol=1e-7 * max(1.0, np.max(np.abs(ref.lam_b))))
            np.testing.assert_allclose(reduced.nu, ref.nu, rtol=1e-7, atol=1e-9)
        run._take_step(1.0, ref, None, Ps)
    assert compared >= 3


def test_reduced_qp_is_refused_where_it_is_not_convex_or_has_fixed_states():
    """solve_if_convex: None for an indefinite reduced Hessian, and at once for a QP with fixed states (a terminal set)."""
    pb, z0, P, scal, guess = _start("ws")
    solver = make_solver("sqp-piqp", {"qp_form": "condensed"})
    run, qp = _iteration(solver, pb, z0, P, scal, guess)
    convex = 0
    for _ in range(5):
        assert not run._evaluate()
        run.q = run.data.c @ run.ev.G
        data = run._qp_data(run.ev.H, run.ev.HN, run.q, -run.ev.g)
        if qp.solve_if_convex(data, 1e-8) is not None:
            convex += 1
            data.H, data.HN = -data.H, -data.HN  # the reduced Hessian negated
            assert qp.solve_if_convex(data, 1e-8) is None
        qp_data, Ps, _ = run._assemble(-run.ev.g)
        run._take_step(1.0, qp.solve(qp_data), None, Ps)
    assert convex >= 2
    pb = problem_for("paper-ws-terminal")
    z0, P, cold = pb.start()
    run, qp = _iteration(make_solver("sqp-piqp", {"qp_form": "condensed"}), pb, z0, P, scal, cold)
    assert qp.cond.n_fixed > 0
    assert not run._evaluate()
    run.q = run.data.c @ run.ev.G
    assert qp.solve_if_convex(run._qp_data(run.ev.H, run.ev.HN, run.q, -run.ev.g), 1e-8) is None
