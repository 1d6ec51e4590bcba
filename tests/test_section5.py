"""Section V: the error coordinates (33)-(36), the terminal-constrained OCP (27)/(30), closed loops."""

import casadi as ca
import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from bench.kkt import kkt_report
from bench.theorems import error_norms, theorem3_check
from problems.error_dynamics import NE, error_control, from_error, to_error
from problems.errors import ScenarioError
from problems.manifold import zpe_state
from problems.paths import Path
from problems.problem import augmented_ode
from problems.ocp import Scalarization
from problems.scenario import parse_scenario
from solvers import make_solver
from problems.vehicle import Vehicle
from tests.helpers import problem_for

RNG = np.random.default_rng(5)


# The printed forms of (35) and (36), written out as the text gives them, to check the project's
# error dynamics (derived by AD) against.
def printed_error_control(vehicle: Vehicle, path: Path, z: ca.SX, omega: ca.SX) -> ca.SX:
    """τ̃ as printed in (35), with p_v = ṗ_v = 0 (9b) and M_ṙ for the printed M_v̇ of τ̃_3 (docs/paper.md, item 1)."""
    V = vehicle
    _, _, pt, ut, vt, rt, s, sdot = ca.vertsplit(z)
    s_, sd_, sdd_ = ca.SX.sym("s"), ca.SX.sym("sd"), ca.SX.sym("sdd")
    nu_p = zpe_state(path, s_, sd_)[3:6]
    nu_dot = ca.jacobian(nu_p, s_) * sd_ + ca.jacobian(nu_p, sd_) * sdd_
    ref = ca.Function("ref", [s_, sd_, sdd_], [nu_p, nu_dot])
    (pu, pv, pr), (dpu, dpv, dpr) = (ca.vertsplit(a) for a in ref(s, sdot, omega[3]))
    u = ut + pu * ca.cos(pt) - pv * ca.sin(pt)
    v = vt + pu * ca.sin(pt) + pv * ca.cos(pt)
    r = rt + pr
    return ca.vertcat(
        omega[0] / V.M_u + V.M_v / V.M_u * v * r - V.X_u / V.M_u * u - V.D_u / V.M_u * u * ca.fabs(u)
        - (dpu * ca.cos(pt) + pu * ca.sin(pt) * rt - dpv * ca.sin(pt) + pv * ca.cos(pt) * rt),
        omega[1] / V.M_v - V.M_u / V.M_v * u * r - V.Y_v / V.M_v * v - V.D_v / V.M_v * v * ca.fabs(v)
        - (dpu * ca.sin(pt) - pu * ca.cos(pt) * rt + dpv * ca.cos(pt) + pv * ca.sin(pt) * rt),
        omega[2] / V.M_r - (V.M_v - V.M_u) / V.M_r * u * v - V.N_r / V.M_r * r
        - V.D_r / V.M_r * r * ca.fabs(r) - dpr,
    )


def printed_error_kinematics(z: ca.SX, p_r: ca.SX) -> ca.SX:
    """(d/dt)(x̃, ỹ, ψ̃) of (36): (p_r ỹ − ũ + ỹ r̃, −p_r x̃ − ṽ − x̃ r̃, −r̃)."""
    xt, yt, _, ut, vt, rt = ca.vertsplit(z[:NE])
    return ca.vertcat(p_r * yt - ut + yt * rt, -p_r * xt - vt - xt * rt, -rt)


def _random_states(n: int) -> np.ndarray:
    """Plant states ξ = (x, y, ψ, u, v, r, s, ṡ) near the sinusoid, ψ anywhere."""
    s = RNG.uniform(-1, 6, n)
    return np.column_stack([s + RNG.normal(0, 0.5, n), np.sin(s) + RNG.normal(0, 0.5, n),
                            RNG.uniform(-6, 6, n), RNG.normal(0, 1, (n, 3)), s, RNG.uniform(0, 1.5, n)])


@pytest.fixture(scope="module")
def lo():
    return problem_for("paper-lo-terminal")


def test_error_map_round_trip_and_zero_on_the_manifold(lo):
    path = lo.scenario.path
    xs = ca.SX.sym("xi", 8)
    T = ca.Function("T", [xs], [to_error(path, xs)])
    T_inv = ca.Function("Ti", [xs], [from_error(path, xs)])
    for xi in _random_states(50):
        back = np.asarray(T_inv(T(xi))).ravel()
        psi_diff = np.angle(np.exp(1j * (back[2] - xi[2])))  # ψ comes back modulo 2π
        assert np.allclose(np.delete(back, 2), np.delete(xi, 2), atol=1e-12) and abs(psi_diff) < 1e-12
        z = lo.augment(xi, 0.0)
        assert np.allclose(lo.augment(lo.plant_state(z), 0.0), z, atol=1e-12)
    s, sd = ca.SX.sym("s"), ca.SX.sym("sd")
    zpe = ca.Function("zpe", [s, sd], [zpe_state(path, s, sd)])
    for s0, sd0 in RNG.uniform([-1, 0], [6, 1.5], (20, 2)):
        on = np.concatenate([np.asarray(zpe(s0, sd0)).ravel(), [s0, sd0]])
        assert np.allclose(lo.error_state(on), 0.0, atol=1e-13)


def test_error_dynamics_match_the_printed_36_and_35(lo):
    """d/dt T(ξ) along the plant ODE equals (36), with τ̃ from our AD and from the printed (35)."""
    sc, path = lo.scenario, lo.scenario.path
    xs, om = ca.SX.sym("xi", 8), ca.SX.sym("w", 4)
    z = to_error(path, xs)
    zdot = ca.jtimes(z, xs, augmented_ode(sc)(xs, om))
    s, sd = ca.SX.sym("s"), ca.SX.sym("sd")
    pr = ca.Function("zpe", [s, sd], [zpe_state(path, s, sd)])(xs[6], xs[7])[5]
    f = ca.Function("f", [xs, om], [zdot, printed_error_kinematics(z, pr), error_control(sc, xs, om),
                                     printed_error_control(sc.vehicle, path, z, om)])
    for xi in _random_states(30):
        w = RNG.uniform([-500, -500, -500, -2], [500, 500, 500, 2])
        zd, kin, tau_ad, tau_35 = (np.asarray(a).ravel() for a in f(xi, w))
        assert np.allclose(zd[:3], kin, atol=1e-10)
        assert np.allclose(zd[3:6], tau_ad, atol=1e-10)
        assert np.allclose(tau_ad, tau_35, atol=1e-9)
        assert np.allclose(zd[6:], [xi[7], w[3]])


@pytest.mark.parametrize("name,scal", [("paper-lo-terminal", Scalarization((1.0, 0.0))),
                                       ("paper-ws-terminal", Scalarization((0.7, 0.3)))])
def test_terminal_constrained_ocp_solved_by_ipopt(name, scal):
    pb = problem_for(name)
    xi = pb.initial_xi()
    z0 = pb.augment(xi, 0.0)
    P = pb.stage_parameters(xi[6])
    r = make_solver("ipopt", {"tol": 1e-10}).solve(pb.ocp, z0, P, scal, pb.cold_start(z0, P))
    assert r.success, r.status
    assert np.max(np.abs(r.Z[-1, :6])) < 1e-8  # ξ̃_N = 0
    # The predicted plant states reach the manifold: ξ̃ = 0 of T⁻¹(z_N) in the plant coordinates.
    assert np.max(np.abs(pb.error_state(pb.plant_state(r.Z[-1])))) < 1e-8
    k = kkt_report(pb.ocp, z0, P, scal, r.U)
    assert k.worst < 1e-6, k


def test_lo_closed_loop_converges_with_theorem3(lo):
    log = run_closed_loop(lo, make_solver("ipopt"), steps=40)
    assert all(r["success"] for r in log.rows[:-1]), {r["status"] for r in log.rows[:-1]}
    e = error_norms(log)
    assert e[-1] < 0.02 * e[0]
    eps = log.column("ctrl_epsilon")[:-1]
    assert np.all(eps[np.isfinite(eps)] >= 0.0)  # the rule's ε, clamped at 0


def test_ws_closed_loop_with_alpha_subproblem_converges():
    pb = problem_for("paper-ws-terminal")
    log = run_closed_loop(pb, make_solver("ipopt"), steps=30)
    assert all(r["success"] for r in log.rows[:-1])
    e = error_norms(log)
    assert e[-1] < 0.1 * e[0]
    alpha = log.column("alpha")[:-1]
    assert np.all((alpha >= 0) & (alpha <= 1))
    # Where (28) was solved and feasible, the applied J_W is within J_α.
    J_W = alpha * log.column("J1")[:-1] + (1 - alpha) * log.column("J2")[:-1]
    J_alpha, ok = log.column("ctrl_J_alpha")[:-1], log.column("ctrl_alpha_feasible")[:-1] == 1
    assert np.all(J_W[ok] <= J_alpha[ok] + 1e-6 * np.maximum(1, np.abs(J_alpha[ok])))


def test_theorem3_holds_where_its_terminal_controller_is_exact():
    """Π̃ = {ξ̃ = 0, ṡ = 0}: κ = 0 keeps it exactly, so Assumption 4 holds and J1 must not increase."""
    pb = problem_for("paper-lo-terminal", terminal="rest")
    log = run_closed_loop(pb, make_solver("ipopt"), steps=40)
    rep = theorem3_check(log)
    assert rep["failed_steps"] == 0 and rep["max_shift_terminal_error"] < 1e-8
    assert rep["J1"]["violations"] == 0, rep["J1"]
    assert rep["error_final"] < 0.02 * rep["error_initial"]


def _parse(**mpc):
    return parse_scenario({"path": {"type": "sinusoid"}, "initial": {"state": [0.5, 0, 0, 0, 0, 0]}, "mpc": mpc})


def test_section5_keys():
    sc = _parse(coordinates="error", formulation="lo")
    assert sc.conventions.path_dynamics == "second-order" and sc.terminal == "origin"
    assert (sc.epsilon_rule, sc.q_eps, sc.alpha_rule) == ("theorem3", 0.1, "logistic")
    assert _parse(coordinates="error").alpha_rule == "subproblem"
    plain = _parse()
    assert (plain.coordinates, plain.terminal, plain.epsilon_rule, plain.alpha_rule) == ("plant", "none", "fixed", "logistic")
    assert _parse(coordinates="error", terminal="box", terminal_box=[0.1] * 6).terminal_box == (0.1,) * 6
    # The authors' conventions (stage costs on ξ_1 … ξ_N) with the error coordinates, and the code's ε options.
    sc = _parse(coordinates="error", formulation="lo", conventions="authors", Q_eps=[0.1] * 6, epsilon_max=15,
                epsilon_offset=5)
    assert sc.conventions.stage_range == "1..N" and sc.conventions.feedforward == "code"
    assert (sc.Q_eps, sc.epsilon_max, sc.epsilon_offset) == ((0.1,) * 6, 15.0, 5.0)
    assert (plain.Q_eps, plain.epsilon_max, plain.epsilon_offset) == (None, None, 0.0)
    assert _parse(coordinates="error", terminal="lqr").terminal == "lqr"
    for mpc, key in (({"terminal": "origin"}, "mpc.terminal"),
                     ({"coordinates": "error", "path_dynamics": "first-order"}, "mpc.path_dynamics"),
                     ({"coordinates": "error", "formulation": "lo", "q_eps": 0.1, "Q_eps": [0.1] * 6}, "mpc.Q_eps"),
                     ({"coordinates": "error", "formulation": "lo", "epsilon_rule": "fixed", "epsilon_max": 1.0},
                      "mpc.epsilon_max"),
                     ({"coordinates": "error", "epsilon_offset": 1.0}, "mpc.epsilon_offset"),
                     ({"epsilon_max": 1.0, "formulation": "lo"}, "mpc.epsilon_max"),
                     ({"coordinates": "error", "q_eps": 0.1}, "mpc.q_eps"),
                     ({"coordinates": "error", "formulation": "lo", "q_eps": 1.0}, "mpc.q_eps"),
                     ({"coordinates": "error", "terminal": "box"}, "mpc.terminal_box"),
                     ({"coordinates": "error", "formulation": "lo", "alpha_rule": "logistic"}, "mpc.alpha_rule")):
        with pytest.raises(ScenarioError) as err:
            _parse(**mpc)
        assert err.value.field == key, (mpc, err.value)


def test_terminal_sets_in_the_ocp():
    box = problem_for("paper-lo-terminal", terminal="box", terminal_box=(0.1,) * 6).ocp
    assert np.allclose(box.terminal_bounds[1][:6], 0.1) and np.isinf(box.terminal_bounds[1][6])
    rest = problem_for("paper-lo-terminal", terminal="rest").ocp
    assert rest.terminal_bounds[0][7] == rest.terminal_bounds[1][7] == 0.0
    assert problem_for("paper-lo-terminal", terminal="none").ocp.lbx_N is None
