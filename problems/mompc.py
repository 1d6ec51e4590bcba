"""The MOMPC path-following problem (11)-(13) compiled into the stage-wise :class:`OCP`.

OCP state z = (x, y, ψ, u, v, r, s, v_s⁻): the augmented state ξ of (11) plus the
path speed v_s applied in the previous stage. The extra entry is an exact
reformulation: it lets the terminal reference ξ_p,N = col(p_x(s_N, v_s,N−1), s_N),
and the stage references of the ``1..N`` convention, depend on the previous
input while every function stays stage-local (block-banded Hessian).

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
from problems.vehicle import vehicle_ode

NXI = 7  # ξ = col(x, s)
NX = 8  # z = col(ξ, v_s⁻)
NU = 4  # ω = col(τ, v_s)
PSI = 2  # index of ψ in ξ


def augmented_ode(scenario: Scenario):
    """ξ̇ = col(f(x, τ), v_s): the vehicle (1)-(2) with the path dynamics (10)."""

    def ode(xi: ca.SX, omega: ca.SX) -> ca.SX:
        return ca.vertcat(vehicle_ode(scenario.vehicle, xi[:6], omega[:3]), omega[3])

    return ode


def _state_error(xi: ca.SX, ref: ca.SX) -> ca.SX:
    e = xi - ref
    return ca.vertcat(e[:PSI], wrap_angle(e[PSI]), e[PSI + 1 :])


@dataclass(frozen=True)
class MOMPCProblem:
    """A scenario compiled once: the OCP plus the problem-side maps a closed loop needs."""

    scenario: Scenario
    ocp: OCP
    _sdot_r: ca.Function
    _path: ca.Function
    _er: ca.Function

    # -- parameters -----------------------------------------------------------------
    def speed_reference(self, s0: float) -> tuple[np.ndarray, np.ndarray]:
        """(s_r, ṡ_r) at the N+1 nodes: s_r,0 = s0, s_r,k+1 = s_r,k + dt ṡ_r(s_r,k) (explicit Euler)."""
        s_r = np.empty(self.ocp.N + 1)
        sdot_r = np.empty(self.ocp.N + 1)
        s_r[0] = s0
        for k in range(self.ocp.N + 1):
            sdot_r[k] = float(self._sdot_r(s_r[k]))
            if k < self.ocp.N:
                s_r[k + 1] = s_r[k] + self.scenario.dt * sdot_r[k]
        return s_r, sdot_r

    def stage_parameters(self, s0: float) -> np.ndarray:
        """P (N+1, 2), rows (s_r,k, ṡ_r,k)."""
        return np.column_stack(self.speed_reference(s0))

    def advance_clock(self, s_clock: float) -> float:
        """One explicit-Euler step of ṡ_r for the ``clock`` speed reference."""
        return s_clock + self.scenario.dt * float(self._sdot_r(s_clock))

    # -- states ---------------------------------------------------------------------
    def initial_xi(self) -> np.ndarray:
        return np.array([*self.scenario.initial_state, self.scenario.initial_s], dtype=float)

    @staticmethod
    def augment(xi: np.ndarray, vs_prev: float) -> np.ndarray:
        return np.concatenate([np.asarray(xi, dtype=float), [vs_prev]])

    def logistic_alpha(self, xi: np.ndarray) -> float:
        """α(Er) = 1/(1 + exp(−β Er)) of (15), Er = ‖η − η_p(s)‖²_K with the heading error wrapped."""
        if self.scenario.alpha is not None:
            return self.scenario.alpha
        er = float(self._er(xi))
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

    def cold_start(self, z0: np.ndarray, P: np.ndarray) -> Guess:
        """Zero forces and v_s = ṡ_r (clipped to its bounds), states rolled out from z0."""
        U = np.zeros((self.ocp.N, NU))
        U[:, 3] = np.clip(P[: self.ocp.N, 1], self.ocp.lbu[3], self.ocp.ubu[3])
        return Guess(self.ocp.rollout(z0, U), U)


def build_problem(scenario: Scenario) -> MOMPCProblem:
    """Compile a scenario into its OCP (one call per scenario; reuse the result)."""
    conv = scenario.conventions
    N, dt, path, W = scenario.horizon, scenario.dt, scenario.path, scenario.weights
    ode = augmented_ode(scenario)
    z = ca.SX.sym("z", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", 2)
    xi, vs_prev, vs = z[:NXI], z[NXI], u[3]
    xi_next = INTEGRATORS[conv.integrator](ode, xi, u, dt)
    dynamics = ca.Function("F", [z, u], [ca.vertcat(xi_next, vs)], ["z", "u"], ["z_next"])

    feedforward = conv.input_reference == "feedforward"

    def input_error(s: ca.SX, sdot: ca.SX) -> ca.SX:
        if not feedforward:
            return u
        return u - ca.vertcat(feedforward_forces(scenario.vehicle, path, s, sdot), sdot)

    s = xi[6]
    # J1 (13a): ξ_p from the predicted s and the path speed paired with this state (NOTES.md, item 6).
    vs_ref = vs if conv.stage_range == "0..N-1" else vs_prev
    r1 = ca.vertcat(_state_error(xi, path_reference(path, s, vs_ref)), input_error(s, vs))
    r1_N = _state_error(xi, path_reference(path, s, vs_prev))
    # J2 (13b): ξ_t from the speed assignment s_r, ṡ_r.
    r2 = ca.vertcat(_state_error(xi, path_reference(path, p[0], p[1])), input_error(p[0], p[1]))
    r2_N = _state_error(xi, path_reference(path, p[0], p[1]))

    def weights(Q, R, P) -> tuple[np.ndarray, np.ndarray]:
        stage = np.tile(np.concatenate([Q, R]), (N, 1))
        terminal = np.asarray(P, dtype=float)
        if conv.stage_range == "1..N":
            stage[0, :NXI] = 0.0  # ξ_0 is fixed: its stage term drops, ξ_N carries Q as well as P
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
    lbu = np.concatenate([-fmax, [conv.vs_min]])
    ubu = np.concatenate([fmax, [conv.vs_max]])
    ocp = OCP(
        N=N, dynamics=dynamics, objectives=tuple(objectives), lbu=lbu, ubu=ubu,
        lbx=np.full(NX, -np.inf), ubx=np.full(NX, np.inf), np_stage=2,
        state_names=STATE_NAMES + ("vs_prev",), input_names=INPUT_NAMES,
    )

    s_sym = ca.SX.sym("s")
    sdot_r = ca.Function("sdot_r", [s_sym], [speed_rate(path, s_sym, scenario.u_ref)])
    xi_sym = ca.SX.sym("xi", NXI)
    eta_err = _state_error(xi_sym, path_reference(path, xi_sym[6], 0))[:3]
    er = ca.Function("Er", [xi_sym], [ca.dot(np.asarray(scenario.K) * eta_err, eta_err)])
    return MOMPCProblem(scenario, ocp, sdot_r, path_function(path), er)
