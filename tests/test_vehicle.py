"""The vehicle model (1)-(2) and its discretisations."""

import casadi as ca
import numpy as np
import pytest

from problems.integrators import INTEGRATORS
from problems.vehicle import Vehicle, inverse_dynamics, make_vehicle, vehicle_ode
from problems.errors import ScenarioError

RNG = np.random.default_rng(0)


def _fd_jacobian(f, x, h=1e-6):
    cols = []
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.column_stack(cols)


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_ad_jacobians_match_finite_differences(integrator):
    v = Vehicle()
    x = ca.SX.sym("x", 6)
    tau = ca.SX.sym("tau", 3)
    ode = lambda x_, t_: vehicle_ode(v, x_, t_)
    xn = INTEGRATORS[integrator](ode, x, tau, 0.1)
    for fn in (ode(x, tau), xn):
        F = ca.Function("F", [x, tau], [fn])
        J = ca.Function("J", [x, tau], [ca.jacobian(fn, ca.vertcat(x, tau))])
        for _ in range(5):
            # Velocities away from 0, where u|u| has a discontinuous second derivative.
            x0 = np.concatenate([RNG.normal(size=3), RNG.uniform(0.2, 1.5, 3) * RNG.choice([-1, 1], 3)])
            t0 = RNG.uniform(-500, 500, 3)
            w0 = np.concatenate([x0, t0])
            fd = _fd_jacobian(lambda w: np.asarray(F(w[:6], w[6:])).ravel(), w0)
            np.testing.assert_allclose(np.asarray(J(x0, t0)), fd, rtol=1e-6, atol=1e-7)


def test_drag_dissipates_energy_with_zero_thrust():
    v = Vehicle()
    x = ca.SX.sym("x", 6)
    xdot = vehicle_ode(v, x, ca.DM.zeros(3))
    M = np.array([v.M_u, v.M_v, v.M_r])
    energy_rate = ca.Function("dT", [x], [ca.dot(M * x[3:], xdot[3:])])  # d/dt ½ νᵀMν
    step = ca.Function("h", [x], [INTEGRATORS["rk4"](lambda a, _: vehicle_ode(v, a, ca.DM.zeros(3)), x, 0, 0.1)])
    for _ in range(20):
        x0 = np.concatenate([RNG.normal(size=3), RNG.normal(size=3)])
        assert float(energy_rate(x0)) < 0
        energies = []
        xk = x0
        for _ in range(50):
            energies.append(0.5 * np.dot(M, xk[3:] ** 2))
            xk = np.asarray(step(xk)).ravel()
        assert np.all(np.diff(energies) < 0)


def test_inverse_dynamics_inverts_the_model():
    v = Vehicle(M_u=300.0, D_r=70.0)
    nu = ca.SX.sym("nu", 3)
    acc = ca.SX.sym("acc", 3)
    tau = inverse_dynamics(v, nu, acc)
    x = ca.vertcat(0, 0, 0.3, nu)
    back = ca.Function("b", [nu, acc], [vehicle_ode(v, x, tau)[3:]])
    n0, a0 = RNG.normal(size=3), RNG.normal(size=3)
    np.testing.assert_allclose(np.asarray(back(n0, a0)).ravel(), a0, atol=1e-12)


def test_yaw_erratum_uses_yaw_inertia():
    # ṙ = F_r / M_ṙ at rest: with M_v̇ in the denominator (the printed typo) it would be F_r / 593.2.
    v = Vehicle()
    rdot = vehicle_ode(v, ca.DM.zeros(6), ca.DM([0, 0, 29.0]))[5]
    assert float(rdot) == pytest.approx(1.0)


def test_vehicle_overrides_and_errors():
    assert make_vehicle({"preset": "falcon", "D_u": 200}).D_u == 200.0
    with pytest.raises(ScenarioError) as e:
        make_vehicle({"M_x": 1.0})
    assert e.value.field == "vehicle.M_x"
    with pytest.raises(ScenarioError) as e:
        make_vehicle({"preset": "orca"})
    assert e.value.field == "vehicle.preset"
    with pytest.raises(ScenarioError) as e:
        make_vehicle({"X_u": float("nan")})
    assert e.value.field == "vehicle.X_u"
