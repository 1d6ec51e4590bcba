"""The compiled OCP against the contract's formulas, computed independently here."""

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from problems.manifold import feedforward_forces, path_reference
from problems.plant import Plant
from tests.helpers import problem_for

RNG = np.random.default_rng(1)


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def _reference_functions(pb):
    s, sd = ca.SX.sym("s"), ca.SX.sym("sd")
    ref = ca.Function("ref", [s, sd], [path_reference(pb.scenario.path, s, sd)])
    ff = ca.Function("ff", [s, sd], [feedforward_forces(pb.scenario.vehicle, pb.scenario.path, s, sd)])
    return (lambda a, b: np.asarray(ref(a, b)).ravel()), (lambda a, b: np.asarray(ff(a, b)).ravel())


def _random_plan(pb):
    N = pb.ocp.N
    U = np.column_stack([RNG.uniform(-400, 400, (N, 3)), RNG.uniform(0.2, 1.5, N)])
    z0 = pb.augment(pb.initial_xi(), 0.3)
    return z0, U, pb.ocp.rollout(z0, U), pb.stage_parameters(0.0)


def _sq(e, w):
    e = np.array(e, dtype=float)
    e[2] = _wrap(e[2])
    return float(np.dot(w, e**2))


def test_paper_convention_objectives_match_the_contract():
    pb = problem_for("paper-ws")
    W, N = pb.scenario.weights, pb.ocp.N
    z0, U, Z, P = _random_plan(pb)
    ref, _ = _reference_functions(pb)
    J1 = sum(_sq(Z[k, :7] - ref(Z[k, 6], U[k, 3]), W.Q1) + np.dot(W.R1, U[k] ** 2) for k in range(N))
    J1 += _sq(Z[N, :7] - ref(Z[N, 6], U[N - 1, 3]), W.P1)  # terminal: v_s of stage N−1
    J2 = sum(_sq(Z[k, :7] - ref(P[k, 0], P[k, 1]), W.Q2) + np.dot(W.R2, U[k] ** 2) for k in range(N))
    J2 += _sq(Z[N, :7] - ref(P[N, 0], P[N, 1]), W.P2)
    np.testing.assert_allclose(pb.ocp.evaluate(Z, U, P), [J1, J2], rtol=1e-12)


def test_authors_convention_objectives_match_the_contract():
    """With the full feed-forward (37) as ω_ref (the `code` one is checked in test_authors_conventions)."""
    base = problem_for("authors-lo")
    pb = problem_for("authors-lo", conventions=replace(base.scenario.conventions, feedforward="full"))
    W, N = pb.scenario.weights, pb.ocp.N
    z0, U, Z, P = _random_plan(pb)
    ref, ff = _reference_functions(pb)
    J1 = J2 = 0.0
    for k in range(1, N + 1):  # stage costs on ξ_1 … ξ_N, paired with ω_{k−1}
        J1 += _sq(Z[k, :7] - ref(Z[k, 6], U[k - 1, 3]), W.Q1)
        J2 += _sq(Z[k, :7] - ref(P[k, 0], P[k, 1]), W.Q2)
    for k in range(1, N + 1):  # input penalty on ω_{k−1} − ω_ref, the reference taken at ξ_k (s_k, s_r,k)
        J1 += np.dot(W.R1, (U[k - 1] - np.r_[ff(Z[k, 6], U[k - 1, 3]), U[k - 1, 3]]) ** 2)
        J2 += np.dot(W.R2, (U[k - 1] - np.r_[ff(P[k, 0], P[k, 1]), P[k, 1]]) ** 2)
    J1 += _sq(Z[N, :7] - ref(Z[N, 6], U[N - 1, 3]), W.P1)
    J2 += _sq(Z[N, :7] - ref(P[N, 0], P[N, 1]), W.P2)
    np.testing.assert_allclose(pb.ocp.evaluate(Z, U, P), [J1, J2], rtol=1e-12)


def test_second_order_objectives_match_the_contract():
    """(39): references at the state ṡ_k, the input s̈ penalised by R, no extra state entry."""
    base = problem_for("paper-ws")
    pb = problem_for("paper-ws", conventions=replace(base.scenario.conventions, path_dynamics="second-order"))
    W, N, dt = pb.scenario.weights, pb.ocp.N, pb.scenario.dt
    U = np.column_stack([RNG.uniform(-400, 400, (N, 3)), RNG.uniform(-1.5, 1.5, N)])
    z0 = np.array([0.5, 0, 0, 0, 0, 0, 0.1, 0.4])
    Z, P = pb.ocp.rollout(z0, U), pb.stage_parameters(0.1)
    assert Z.shape == (N + 1, 8)
    np.testing.assert_allclose(Z[1:, 6], Z[:-1, 6] + dt * Z[:-1, 7] + dt**2 / 2 * U[:, 3], atol=1e-12)  # RK4 is exact here
    ref, _ = _reference_functions(pb)
    J1 = sum(_sq(Z[k, :7] - ref(Z[k, 6], Z[k, 7]), W.Q1) + np.dot(W.R1, U[k] ** 2) for k in range(N))
    J1 += _sq(Z[N, :7] - ref(Z[N, 6], Z[N, 7]), W.P1)
    J2 = sum(_sq(Z[k, :7] - ref(P[k, 0], P[k, 1]), W.Q2) + np.dot(W.R2, U[k] ** 2) for k in range(N))
    J2 += _sq(Z[N, :7] - ref(P[N, 0], P[N, 1]), W.P2)
    np.testing.assert_allclose(pb.ocp.evaluate(Z, U, P), [J1, J2], rtol=1e-12)
    assert pb.ocp.lbx[7] == 0.0 and pb.ocp.ubx[7] == 2.0 and pb.ocp.ubu[3] == pb.scenario.sddot_max


@pytest.mark.parametrize("name", ["paper-ws", "authors-ws"])
def test_dynamics_are_stage_local_and_carry_the_previous_path_speed(name):
    pb = problem_for(name)
    z0, U, Z, _ = _random_plan(pb)
    np.testing.assert_array_equal(Z[1:, 7], U[:, 3])
    plant = Plant(pb.scenario)
    for k in range(pb.ocp.N):  # the default plant integrates the same h
        np.testing.assert_allclose(plant.step(Z[k, :7], U[k]), Z[k + 1, :7], rtol=1e-14, atol=1e-14)


def test_euler_and_rk4_differ():
    a, b = problem_for("paper-ws"), problem_for("authors-ws")
    z0, U, Za, _ = _random_plan(a)
    Zb = b.ocp.rollout(z0, U)
    assert np.max(np.abs(Za - Zb)) > 1e-4


def test_speed_reference_and_cold_start():
    pb = problem_for("paper-ws")
    s_r, sdot_r = pb.speed_reference(0.7)
    assert s_r[0] == 0.7
    np.testing.assert_allclose(sdot_r, 1.0 / np.sqrt(1 + np.cos(s_r) ** 2), rtol=1e-12)
    np.testing.assert_allclose(np.diff(s_r), pb.scenario.dt * sdot_r[:-1], rtol=1e-12)
    z0 = pb.augment(pb.initial_xi(), 0.0)
    guess = pb.cold_start(z0, pb.stage_parameters(0.7))
    np.testing.assert_array_equal(guess.U[:, :3], 0.0)
    np.testing.assert_allclose(guess.U[:, 3], sdot_r[:-1])
    np.testing.assert_allclose(guess.Z, pb.ocp.rollout(z0, guess.U))


def test_logistic_weight():
    pb = problem_for("paper-ws", beta=2.0)
    xi = pb.initial_xi()  # (0.5, 0, 0), path at s = 0: (0, 0, π/4)
    er = 0.25 + (np.pi / 4) ** 2
    assert pb.logistic_alpha(xi) == pytest.approx(1 / (1 + np.exp(-2.0 * er)), rel=1e-12)
    assert problem_for("paper-ws", alpha=0.3).logistic_alpha(xi) == 0.3
