"""What the plain (11)-(13) and the Section V problems share: the MOMPCProblem and its parts.

A :class:`MOMPCProblem` is a scenario compiled once: the backend-neutral OCP plus the
problem-side maps a closed loop needs (speed reference (40), path, the logistic
indicator Er of (15)). problems/mompc.py builds the plain problem, problems/error_dynamics.py
the Section V one, problems/build.py picks between them.

Stage parameters p_k = (s_r,k, ṡ_r,k), k = 0 … N: the speed-assignment reference of J2.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from problems.manifold import path_reference, speed_rate, wrap_angle
from problems.ocp import OCP, Guess
from problems.paths import path_function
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


def state_error(xi: ca.SX, ref: ca.SX) -> ca.SX:
    """ξ − ref on (x, s), the heading error wrapped to (−π, π]."""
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


def problem_parts(scenario: Scenario) -> tuple[ca.Function, ca.Function, ca.Function, ca.Function]:
    """The problem-side maps besides the OCP: ṡ_r(s), the speed reference, the path, Er of (15)."""
    N, dt, path = scenario.horizon, scenario.dt, scenario.path
    s_sym = ca.SX.sym("s")
    sdot_r = ca.Function("sdot_r", [s_sym], [speed_rate(path, s_sym, scenario.u_ref)])
    xi_sym = ca.SX.sym("xi", NREF)
    eta_err = state_error(xi_sym, path_reference(path, xi_sym[6], 0))[:3]
    er = ca.Function("Er", [xi_sym], [ca.dot(np.asarray(scenario.K) * eta_err, eta_err)])
    s_nodes = [ca.SX.sym("s0")]
    rates = []
    for k in range(N + 1):
        rates.append(sdot_r(s_nodes[-1]))
        if k < N:
            s_nodes.append(s_nodes[-1] + dt * rates[-1])
    speed_reference = ca.Function("speed_reference", [s_nodes[0]], [ca.vertcat(*s_nodes), ca.vertcat(*rates)])
    return sdot_r, speed_reference, path_function(path), er
