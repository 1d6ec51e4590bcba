"""The MOMPC path-following problem (11)-(13) compiled into the stage-wise :class:`OCP`.

Path dynamics (10), ṡ = v_s (the default): OCP state z = (x, y, ψ, u, v, r, s, v_s⁻),
the augmented state ξ of (11) plus the path speed v_s applied in the previous stage.
The extra entry is an exact reformulation: it lets the terminal reference
ξ_p,N = col(p_x(s_N, v_s,N−1), s_N), and the stage references of the ``1..N``
convention, depend on the previous input while every function stays stage-local
(block-banded Hessian).

Path dynamics (39), s̈ = v_s (``path_dynamics = "second-order"``): ṡ is a state,
z = ξ = (x, y, ψ, u, v, r, s, ṡ), the path input is s̈, the references use the
state ṡ, and forward motion vs_min ≤ ṡ ≤ vs_max is a state bound.

Stage parameters p_k = (s_r,k, ṡ_r,k), k = 0 … N: the speed-assignment reference of J2.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from problems.integrators import INTEGRATORS
from problems.manifold import feedforward_forces, path_reference, speed_rate, wrap_angle
from problems.ocp import OCP, Guess, Objective
from problems.paths import path_function
from problems.presets import INPUT_NAMES, STATE_NAMES
from problems.scenario import Scenario
from problems.vehicle import Vehicle, vehicle_ode

NU = 4  # ω = col(τ, path input)
NREF = 7  # the residual compares col(x, s) with its reference, (13)
PSI = 2  # index of ψ in ξ


def second_order(scenario: Scenario) -> bool:
    return scenario.conventions.path_dynamics == "second-order"


def state_size(scenario: Scenario) -> int:
    """Length of ξ: 7 under (10), 8 under (39) (ṡ appended)."""
    return 8 if second_order(scenario) else 7


def augmented_ode(scenario: Scenario, vehicle: Vehicle | None = None, drift: ca.DM | None = None):
    """ξ̇ = col(f(x, τ), v_s) with (10), or col(f(x, τ), ṡ, s̈) with (39)."""
    vehicle = vehicle or scenario.vehicle
    drift = ca.DM.zeros(6) if drift is None else drift

    def ode(xi: ca.SX, omega: ca.SX) -> ca.SX:
        x_dot = vehicle_ode(vehicle, xi[:6], omega[:3]) + drift
        if second_order(scenario):
            return ca.vertcat(x_dot, xi[7], omega[3])
        return ca.vertcat(x_dot, omega[3])

    return ode


def _state_error(xi: ca.SX, ref: ca.SX) -> ca.SX:
    e = xi[:NREF] - ref
    return ca.vertcat(e[:PSI], wrap_angle(e[PSI]), e[PSI + 1 :])


@dataclass(frozen=True)
class MOMPCProblem:
    """A scenario compiled once: the OCP plus the problem-side maps a closed loop needs."""

    scenario: Scenario
    ocp: OCP
    _sdot_r: ca.Function
    _speed_reference: ca.Function  # s0 -> (s_r, ṡ_r) over the N+1 nodes, compiled once
    _path: ca.Function
    _er: ca.Function

    # -- parameters -----------------------------------------------------------------
    def speed_reference(self, s0: float) -> tuple[np.ndarray, np.ndarray]:
        """(s_r, ṡ_r) at the N+1 nodes: s_r,0 = s0, s_r,k+1 = s_r,k + dt ṡ_r(s_r,k) (explicit Euler)."""
        s_r, sdot_r = self._speed_reference(s0)
        return np.asarray(s_r).ravel(), np.asarray(sdot_r).ravel()

    def stage_parameters(self, s0: float) -> np.ndarray:
        """P (N+1, 2), rows (s_r,k, ṡ_r,k)."""
        return np.column_stack(self.speed_reference(s0))

    def advance_clock(self, s_clock: float) -> float:
        """One explicit-Euler step of ṡ_r for the ``clock`` speed reference."""
        return s_clock + self.scenario.dt * float(self._sdot_r(s_clock))

    # -- states ---------------------------------------------------------------------
    def initial_xi(self) -> np.ndarray:
        sdot = [self.scenario.initial_sdot] if second_order(self.scenario) else []
        return np.array([*self.scenario.initial_state, self.scenario.initial_s, *sdot], dtype=float)

    def augment(self, xi: np.ndarray, vs_prev: float) -> np.ndarray:
        """The OCP's initial state z_0 from the measured ξ and the path input last applied."""
        xi = np.asarray(xi, dtype=float)
        return xi.copy() if second_order(self.scenario) else np.concatenate([xi, [vs_prev]])

    def plant_trajectory(self, Z: np.ndarray) -> np.ndarray:
        """The plant states ξ_0 … ξ_N, rows, of OCP states Z (N+1, nx): here ξ is the head of z."""
        return np.asarray(Z)[:, : state_size(self.scenario)]

    def logistic_alpha(self, xi: np.ndarray) -> float:
        """α(Er) = 1/(1 + exp(−β Er)) of (15), Er = ‖η − η_p(s)‖²_K with the heading error wrapped."""
        if self.scenario.alpha is not None:
            return self.scenario.alpha
        er = float(self._er(np.asarray(xi)[:NREF]))
        return float(1.0 / (1.0 + np.exp(-self.scenario.beta * er)))

    def path_point(self, s: float) -> np.ndarray:
        return np.asarray(self._path(s)[0]).ravel()

    def path_heading(self, s: float) -> float:
        """Direction of the path tangent p'(s), radians."""
        dp = np.asarray(self._path(s)[1]).ravel()
        return float(np.arctan2(dp[1], dp[0]))

    def path_error(self, xi: np.ndarray) -> float:
        """‖(x, y) − p(s)‖."""
        return float(np.linalg.norm(np.asarray(xi[:2]) - self.path_point(xi[6])))

    def nominal_inputs(self, P: np.ndarray) -> np.ndarray:
        """Zero forces and v_s = ṡ_r (clipped to its bounds; s̈ = 0 under (39)), (N, 4)."""
        U = np.zeros((self.ocp.N, NU))
        if not second_order(self.scenario):
            U[:, 3] = np.clip(P[: self.ocp.N, 1], self.ocp.lbu[3], self.ocp.ubu[3])
        return U

    def start(self, xi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, Guess]:
        """(z_0, P, cold start) of a single solve at ξ (the initial state by default), v_s⁻ = 0, s_r,0 = s."""
        xi = self.initial_xi() if xi is None else np.asarray(xi, dtype=float)
        z0 = self.augment(xi, 0.0)
        P = self.stage_parameters(xi[6])
        return z0, P, self.cold_start(z0, P)

    def cold_start(self, z0: np.ndarray, P: np.ndarray) -> Guess:
        """The nominal inputs with the states rolled out from z0."""
        U = self.nominal_inputs(P)
        return Guess(self.ocp.rollout(z0, U), U)


def build_problem(scenario: Scenario) -> MOMPCProblem:
    """Compile a scenario into its OCP (one call per scenario; reuse the result)."""
    if scenario.coordinates == "error":
        from problems.error_dynamics import build_error_problem  # Section V; imports this module

        return build_error_problem(scenario)
    conv = scenario.conventions
    N, dt, path, W = scenario.horizon, scenario.dt, scenario.path, scenario.weights
    second = second_order(scenario)
    ode = augmented_ode(scenario)
    s_sym = ca.SX.sym("s")
    sdot_r = ca.Function("sdot_r", [s_sym], [speed_rate(path, s_sym, scenario.u_ref)])
    n_xi = state_size(scenario)
    nx = n_xi if second else n_xi + 1
    z = ca.SX.sym("z", nx)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", 2)
    xi = z[:n_xi]
    xi_next = INTEGRATORS[conv.integrator](ode, xi, u, dt)
    if second:
        z_next = xi_next
        # The path speed of every reference is the state ṡ; the path input is s̈.
        sdot_stage = sdot_terminal = xi[7]
        sddot = u[3]
    else:
        z_next = ca.vertcat(xi_next, u[3])
        # J1's reference pairs ξ_k with v_s,k (0..N-1) or v_s,k−1 (1..N); ξ_N with v_s,N−1 (docs/paper.md, item 6).
        sdot_stage = u[3] if conv.stage_range == "0..N-1" else z[n_xi]
        sdot_terminal = z[n_xi]
        sddot = 0
    dynamics = ca.Function("F", [z, u], [z_next], ["z", "u"], ["z_next"])

    def input_error(s: ca.SX, sdot: ca.SX, s_accel: ca.SX, path_input: ca.SX) -> ca.SX:
        if conv.input_reference == "none":
            return u
        tau_ref = feedforward_forces(scenario.vehicle, path, s, sdot, s_accel)
        return u - ca.vertcat(tau_ref, path_input)

    s = xi[6]
    # Where ω_k's feed-forward reference is taken: at the state it starts from (0..N-1), or, when
    # ω_k is paired with the state ξ_k+1 it produced (1..N), there: s_k+1 from the dynamics and
    # s_r,k+1 = s_r,k + dt ṡ_r,k from the speed-reference recursion, both exact and stage-local.
    if conv.stage_range == "1..N":
        s_in, sdot_in = xi_next[6], (xi_next[7] if second else u[3])
        sr_in = p[0] + dt * p[1]
        sdr_in = sdot_r(sr_in)
    else:
        s_in, sdot_in = s, (xi[7] if second else u[3])
        sr_in, sdr_in = p[0], p[1]
    # J1 (13a): ξ_p from the predicted s; the path input is its own reference (not penalised).
    r1 = ca.vertcat(_state_error(xi, path_reference(path, s, sdot_stage)), input_error(s_in, sdot_in, sddot, u[3]))
    r1_N = _state_error(xi, path_reference(path, s, sdot_terminal))
    # J2 (13b): ξ_t from the speed assignment s_r, ṡ_r (at constant ṡ_r: s̈_r = 0).
    r2 = ca.vertcat(_state_error(xi, path_reference(path, p[0], p[1])),
                    input_error(sr_in, sdr_in, 0, 0 if second else sdr_in))
    r2_N = _state_error(xi, path_reference(path, p[0], p[1]))

    def weights(Q, R, P) -> tuple[np.ndarray, np.ndarray]:
        stage = np.tile(np.concatenate([Q, R]), (N, 1))
        terminal = np.asarray(P, dtype=float)
        if conv.stage_range == "1..N":
            stage[0, :NREF] = 0.0  # ξ_0 is fixed: its stage term drops, ξ_N carries Q as well as P
            terminal = terminal + np.asarray(Q)
        return stage, terminal

    objectives = []
    for name, r, rN, (Q, R, P) in (("J1", r1, r1_N, (W.Q1, W.R1, W.P1)), ("J2", r2, r2_N, (W.Q2, W.R2, W.P2))):
        stage_w, term_w = weights(Q, R, P)
        objectives.append(Objective(
            name,
            ca.Function(f"r_{name}", [z, u, p], [r], ["z", "u", "p"], ["r"]),
            stage_w,
            ca.Function(f"rN_{name}", [z, p], [rN], ["z", "p"], ["r"]),
            term_w,
        ))

    fmax = np.asarray(scenario.force_max)
    lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
    if second:
        lbu = np.concatenate([-fmax, [-scenario.sddot_max]])
        ubu = np.concatenate([fmax, [scenario.sddot_max]])
        lbx[7], ubx[7] = conv.vs_min, conv.vs_max  # forward motion ṡ ≥ 0 as a state bound
        names = STATE_NAMES + ("sdot",), INPUT_NAMES[:3] + ("sddot",)
    else:
        lbu = np.concatenate([-fmax, [conv.vs_min]])
        ubu = np.concatenate([fmax, [conv.vs_max]])
        names = STATE_NAMES + ("vs_prev",), INPUT_NAMES
    ocp = OCP(
        N=N, dynamics=dynamics, objectives=tuple(objectives), lbu=lbu, ubu=ubu,
        lbx=lbx, ubx=ubx, np_stage=2, state_names=names[0], input_names=names[1],
    )

    return MOMPCProblem(scenario, ocp, *build_problem_parts(scenario))


def build_problem_parts(scenario: Scenario) -> tuple[ca.Function, ca.Function, ca.Function, ca.Function]:
    """The problem-side maps besides the OCP: ṡ_r(s), the speed reference, the path, Er of (15)."""
    N, dt, path = scenario.horizon, scenario.dt, scenario.path
    s_sym = ca.SX.sym("s")
    sdot_r = ca.Function("sdot_r", [s_sym], [speed_rate(path, s_sym, scenario.u_ref)])
    xi_sym = ca.SX.sym("xi", NREF)
    eta_err = _state_error(xi_sym, path_reference(path, xi_sym[6], 0))[:3]
    er = ca.Function("Er", [xi_sym], [ca.dot(np.asarray(scenario.K) * eta_err, eta_err)])
    s_nodes = [ca.SX.sym("s0")]
    rates = []
    for k in range(N + 1):
        rates.append(sdot_r(s_nodes[-1]))
        if k < N:
            s_nodes.append(s_nodes[-1] + dt * rates[-1])
    speed_reference = ca.Function("speed_reference", [s_nodes[0]], [ca.vertcat(*s_nodes), ca.vertcat(*rates)])
    return sdot_r, speed_reference, path_function(path), er
