"""The ZPE manifold (9), the speed assignment (40), the feedforward (37) and the heading wrap."""

import casadi as ca
import numpy as np
import pytest

from problems.integrators import rk4
from problems.manifold import feedforward_forces, speed_rate, zpe_state
from problems.build import build_problem
from problems.paths import make_path
from problems.scenario import parse_scenario
from problems.vehicle import Vehicle, vehicle_ode

PATHS = [
    {"type": "sinusoid"},
    {"type": "sinusoid", "amplitude": 2.0, "wavenumber": 0.5},
    {"type": "line", "origin": [1.0, -2.0], "heading": 2.5},
    {"type": "circle", "radius": 3.0},
    {"type": "figure8", "size": 4.0},
    {"type": "waypoints", "points": [[0, 0], [3, 1], [6, -1], [9, 1.5]]},
]


def _manifold_functions(spec, vehicle=Vehicle()):
    path = make_path(spec)
    s, sdot = ca.SX.sym("s"), ca.SX.sym("sdot")
    ref = ca.Function("ref", [s, sdot], [zpe_state(path, s, sdot)])
    tau = ca.Function("tau", [s, sdot], [feedforward_forces(vehicle, path, s, sdot)])
    return ref, tau


def _integrate(ode, x0, sdot, s0, T=2.0, h=1e-3):
    """RK4 of ẋ = ode(x, s) with s(t) = s0 + ṡ t appended as the last state."""
    x = ca.SX.sym("x", len(x0) + 1)
    step = ca.Function("step", [x], [rk4(lambda y, _: ca.vertcat(ode(y[:-1], y[-1]), sdot), x, 0, h)])
    y = np.concatenate([x0, [s0]])
    for _ in range(round(T / h)):
        y = np.asarray(step(y)).ravel()
    return y[:-1], y[-1]


@pytest.mark.parametrize("spec", PATHS, ids=lambda s: s["type"])
def test_kinematics_along_the_manifold_reproduce_the_path(spec):
    """(32): driving the kinematics (1) with (p_u, p_v, p_r) keeps (x, y, ψ) at (p(s), p_ψ(s))."""
    ref, _ = _manifold_functions(spec)
    sdot, s0 = 0.7, 0.4

    def kinematics(eta, s):
        r = ref(s, sdot)
        u, v, om = r[3], r[4], r[5]
        return ca.vertcat(u * ca.cos(eta[2]) - v * ca.sin(eta[2]), u * ca.sin(eta[2]) + v * ca.cos(eta[2]), om)

    eta0 = np.asarray(ref(s0, sdot)).ravel()[:3]
    eta, s_end = _integrate(kinematics, eta0, sdot, s0)
    target = np.asarray(ref(s_end, sdot)).ravel()[:3]
    np.testing.assert_allclose(eta[:2], target[:2], atol=1e-8)
    assert abs(np.angle(np.exp(1j * (eta[2] - target[2])))) < 1e-8


@pytest.mark.parametrize("spec", PATHS, ids=lambda s: s["type"])
def test_feedforward_holds_the_vehicle_on_the_manifold(spec):
    """(37): the inverse dynamics along the manifold make the full model (1)-(2) stay on it."""
    vehicle = Vehicle()
    ref, tau = _manifold_functions(spec, vehicle)
    sdot, s0 = 0.6, 0.3

    def full(x, s):
        return vehicle_ode(vehicle, x, tau(s, sdot))

    x, s_end = _integrate(full, np.asarray(ref(s0, sdot)).ravel(), sdot, s0)
    target = np.asarray(ref(s_end, sdot)).ravel()
    np.testing.assert_allclose(x[[0, 1, 3, 4, 5]], target[[0, 1, 3, 4, 5]], atol=1e-7)


def test_speed_assignment():
    """(40): ṡ_r = u_r / |p'(s)|."""
    s = ca.SX.sym("s")
    circle = ca.Function("c", [s], [speed_rate(make_path({"type": "circle", "radius": 2.0}), s, 1.3)])
    assert float(circle(5.0)) == pytest.approx(1.3)
    sinus = ca.Function("c", [s], [speed_rate(make_path({"type": "sinusoid"}), s, 1.0)])
    assert float(sinus(0.0)) == pytest.approx(1 / np.sqrt(2))
    assert float(sinus(np.pi / 2)) == pytest.approx(1.0)


def test_heading_wrap_circle_traversed_twice_has_no_cost_spike():
    scenario = parse_scenario({"path": {"type": "circle", "radius": 2.0}, "initial": {"state": [0, -2, 0, 0, 0, 0]}})
    pb = build_problem(scenario)
    ref, _ = _manifold_functions({"type": "circle", "radius": 2.0})
    J1 = pb.ocp.objectives[0]
    sdot = 0.5
    heading_residuals = []
    unwrapped = 0.0
    for s in np.linspace(0, 2 * 2 * np.pi * 2.0, 2001):  # twice around
        xi = np.asarray(ref(s, sdot)).ravel()
        # The vehicle's heading keeps growing (it is never wrapped); the path's p_ψ jumps by 2π.
        unwrapped = s / 2.0 if s else 0.0
        xi[2] = unwrapped + 0.1
        z = np.concatenate([xi, [s], [sdot]])
        u = np.array([0, 0, 0, sdot])
        r = np.asarray(J1.stage_residual(z, u, [s, sdot])).ravel()
        heading_residuals.append(r[2])
        assert np.all(np.abs(r[[0, 1, 3, 4, 5, 6]]) < 1e-9)
        assert pb.logistic_alpha(z[:7]) == pytest.approx(1 / (1 + np.exp(-0.01)), rel=1e-9)
    np.testing.assert_allclose(heading_residuals, 0.1, atol=1e-9)


@pytest.mark.parametrize("spec", PATHS, ids=lambda s: s["type"])
def test_code_feedforward_is_37_without_its_acceleration_terms(spec):
    """feedforward = "code": (37) less M_u̇ ṗ_u and M_ṙ ṗ_r (F_v is the same, p_v = 0 on the manifold)."""
    from problems.manifold import code_feedforward_forces, input_feedforward

    vehicle = Vehicle()
    path = make_path(spec)
    s, sdot = ca.SX.sym("s"), ca.SX.sym("sdot")
    nu = zpe_state(path, s, sdot)[3:6]
    nu_dot = ca.jacobian(nu, s) * sdot
    f = ca.Function("f", [s, sdot], [feedforward_forces(vehicle, path, s, sdot), code_feedforward_forces(vehicle, path, s, sdot),
                                     input_feedforward("code", vehicle, path, s, sdot, 0.7), nu_dot])
    for s0, sd0 in ((0.3, 0.6), (1.7, 1.1), (4.0, 0.2)):
        full, code, code2, nd = (np.asarray(a).ravel() for a in f(s0, sd0))
        np.testing.assert_allclose(full - code, [vehicle.M_u * nd[0], 0.0, vehicle.M_r * nd[2]], atol=1e-9)
        np.testing.assert_allclose(code2, code, atol=0)  # s̈ never enters the code's form
