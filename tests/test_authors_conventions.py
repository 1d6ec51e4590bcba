"""The `authors` preset against the authors' code conventions, re-implemented here from docs/paper.md.

The WS first step of the built-in `authors-ws` is recomputed by a single-shooting CasADi
problem written from the description in docs/paper.md ("The text against the authors'
code"): forward Euler, stage costs on ξ_1 … ξ_N with ω_k−1, the code's reduced ω_ref
(`feedforward = "code"`), v_s in [−100, 100], the logistic α (15). Nothing of the
project's problem code is called for it.
"""

import casadi as ca
import numpy as np
import pytest

from bench.controller import MOMPCController
from problems.presets import WEIGHT_PRESETS
from solvers import make_solver
from tests.helpers import problem_for

# The Falcon parameters (docs/paper.md, item 2) and the Section VI settings.
M_U, M_V, M_R = 283.6, 593.2, 29.0
X_U, Y_V, N_R = 26.9, 35.8, 3.5
D_U, D_V, D_R = 241.3, 503.8, 76.9
N, DT, U_REF, BETA = 10, 0.1, 1.0, 1.0
F_MAX, VS_MAX = 500.0, 100.0
XI0 = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def _path(s):
    """p(s) = (s, sin s): p, p', p''."""
    return (s, ca.sin(s)), (1.0, ca.cos(s)), (0.0, -ca.sin(s))


def _manifold(s, sdot):
    """(p_x, p_y, p_ψ, p_u, p_v, p_r) of (9) at (s, ṡ)."""
    p, dp, ddp = _path(s)
    n2 = dp[0] ** 2 + dp[1] ** 2
    return ca.vertcat(p[0], p[1], ca.atan2(dp[1], dp[0]), ca.sqrt(n2) * sdot, 0,
                      (dp[0] * ddp[1] - dp[1] * ddp[0]) / n2 * sdot)


def _code_omega_ref(s, sdot, path_input):
    """The code's reduced feed-forward: damping and Coriolis terms only, then the path input."""
    m = _manifold(s, sdot)
    pu, pr = m[3], m[5]
    return ca.vertcat(X_U * pu + D_U * pu * ca.fabs(pu), M_U * pu * pr, N_R * pr + D_R * pr * ca.fabs(pr), path_input)


def _euler(xi, w):
    x, y, psi, u, v, r, s = ca.vertsplit(xi)
    Fu, Fv, Fr, vs = ca.vertsplit(w)
    return xi + DT * ca.vertcat(
        u * ca.cos(psi) - v * ca.sin(psi), u * ca.sin(psi) + v * ca.cos(psi), r,
        (M_V * v * r - X_U * u - D_U * u * ca.fabs(u) + Fu) / M_U,
        (-M_U * u * r - Y_V * v - D_V * v * ca.fabs(v) + Fv) / M_V,
        ((M_U - M_V) * u * v - N_R * r - D_R * r * ca.fabs(r) + Fr) / M_R, vs)


def _err(xi, ref7):
    e = xi - ref7
    return ca.vertcat(e[0], e[1], ca.atan2(ca.sin(e[2]), ca.cos(e[2])), e[3:])


def _sdot_r(s):
    return U_REF / ca.sqrt(1.0 + ca.cos(s) ** 2)  # (40)


def authors_ws_first_input() -> np.ndarray:
    W = WEIGHT_PRESETS["paper-ws"]
    Q1, Q2, P1, P2, R1, R2 = (np.diag(getattr(W, k)) for k in ("Q1", "Q2", "P1", "P2", "R1", "R2"))
    xi0 = XI0
    m0 = np.asarray(ca.evalf(_manifold(xi0[6], 0))).ravel()
    e_psi = np.arctan2(np.sin(xi0[2] - m0[2]), np.cos(xi0[2] - m0[2]))
    alpha = 1.0 / (1.0 + np.exp(-BETA * ((xi0[0] - m0[0]) ** 2 + (xi0[1] - m0[1]) ** 2 + e_psi**2)))
    U = ca.SX.sym("U", 4, N)
    xi, s_r = ca.DM(xi0), xi0[6]
    J1 = J2 = 0
    for k in range(1, N + 1):
        w = U[:, k - 1]
        xi = _euler(xi, w)
        s_r = s_r + DT * _sdot_r(s_r)  # s_r,k from the restart s_r,0 = s(t)
        ref1 = ca.vertcat(_manifold(xi[6], w[3]), xi[6])
        ref2 = ca.vertcat(_manifold(s_r, _sdot_r(s_r)), s_r)
        e1, e2 = _err(xi, ref1), _err(xi, ref2)
        d1, d2 = w - _code_omega_ref(xi[6], w[3], w[3]), w - _code_omega_ref(s_r, _sdot_r(s_r), _sdot_r(s_r))
        J1 += ca.bilin(Q1, e1, e1) + ca.bilin(R1, d1, d1)
        J2 += ca.bilin(Q2, e2, e2) + ca.bilin(R2, d2, d2)
        if k == N:
            J1 += ca.bilin(P1, e1, e1)
            J2 += ca.bilin(P2, e2, e2)
    nlp = {"x": ca.vec(U), "f": alpha * J1 + (1 - alpha) * J2}
    solver = ca.nlpsol("authors_ws", "ipopt", nlp, {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                                                    "ipopt.tol": 1e-12, "ipopt.bound_relax_factor": 0.0,
                                                    "ipopt.max_iter": 1000})
    lb = np.tile([-F_MAX, -F_MAX, -F_MAX, -VS_MAX], N)
    x0 = np.tile([0.0, 0.0, 0.0, float(_sdot_r(0.0))], N)
    sol = solver(x0=x0, lbx=lb, ubx=-lb)
    assert solver.stats()["success"], solver.stats()["return_status"]
    return np.asarray(sol["x"]).ravel()[:4]


def test_authors_ws_first_step_matches_an_independent_implementation_of_the_code():
    pb = problem_for("authors-ws")
    assert pb.scenario.conventions.feedforward == "code"
    xi = pb.initial_xi()
    d = MOMPCController(pb, make_solver("ipopt", {"tol": 1e-10})).decide(xi, 0.0, xi[6])
    assert d.success, d.status
    ref = authors_ws_first_input()
    np.testing.assert_allclose(d.omega, ref, rtol=1e-6, atol=1e-6)
    # The measured first step of the code is v_s = 1.529, F_r = −489.6; the reduced ω_ref gets v_s to 1e-3
    # (the rest of F_r is the code's sinusoid-specific term, not reproduced: docs/paper.md).
    assert d.omega[3] == pytest.approx(1.529, abs=1.5e-3)


def test_feedforward_switch_full_keeps_every_term_of_37():
    from dataclasses import replace

    sc = problem_for("authors-ws").scenario
    full = problem_for("authors-ws", conventions=replace(sc.conventions, feedforward="full"))
    xi = full.initial_xi()
    d = MOMPCController(full, make_solver("ipopt", {"tol": 1e-10})).decide(xi, 0.0, xi[6])
    assert d.success and d.omega[3] == pytest.approx(1.580, abs=1e-3) and d.omega[2] == pytest.approx(-497.5, abs=0.1)
