"""Section V: the MOMPC problem as the regulation of the error dynamics (25), Remark 3.

Plant state ξ = (x, y, ψ, u, v, r, s, ṡ) under the path dynamics (39), input
ω = (F_u, F_v, F_r, s̈). The error coordinates of (33)-(34), taken about the ZPE
manifold p_x(s, ṡ) of (9),

    x̃ = −cos ψ e_x − sin ψ e_y,  ỹ = sin ψ e_x − cos ψ e_y,  ψ̃ = −wrap(ψ − p_ψ),
    ũ = u − p_u cos ψ̃ + p_v sin ψ̃,  ṽ = v − p_u sin ψ̃ − p_v cos ψ̃,  r̃ = r − p_r,

with (e_x, e_y) = (x − p_x, y − p_y) (the kinematic error in the vessel-parallel frame)

(the third row of (34) is garbled in the text; r̃ = r − p_r is what (35)-(36) use),
give the OCP state z = (x̃, ỹ, ψ̃, ũ, ṽ, r̃, s, ṡ): a diffeomorphism of ξ for fixed
(s, ṡ), with ξ̃ = 0 exactly on the manifold.

Choices (docs/section5.md):
- OCP input = the physical ω, so the input set Ω̃ is the thrust box and the closed
  loop applies the OCP's first input unchanged. The error control ω̃ = τ̃ of (35) is
  a function of (z, ω); it enters J1 as a residual.
- Error dynamics h̃ = T ∘ h ∘ T⁻¹: the plant's discretisation h (RK4 or Euler) in ξ,
  mapped back to the error coordinates, so the prediction is exact for the plant.
- J1 (38): L1 = ‖ξ̃‖²_Q1 + ‖τ̃‖²_R1 on the six error coordinates (the zero
  entries of ξ̃ = col(η̃, ṽ, 0), ω̃ = col(τ̃, 0) are left out), E1 = ‖ξ̃_N‖²_P1
  (``terminal = "lqr"``: E1 = ξ̃_NᵀPξ̃_N, P from the DARE, problems/terminal.py).
  J2 as (13b), on ξ = T⁻¹(z), as the plain second-order problem builds it, its input
  reference per ``input_reference`` and ``feedforward``.
- ``stage_range = "1..N"`` (the authors' code): the stage costs sit on ξ_1 … ξ_N, ξ_k
  paired with ω_k−1: τ̃ of stage k is τ̃(h(ξ_k, ω_k), ω_k), i.e. at the state the input
  produced (its path acceleration s̈_k); ξ_0's state term drops and ξ_N carries Q as well
  as P; J2's feed-forward is taken at (s_r,k+1, ṡ_r(s_r,k+1)), as in the plain problem.
  Theorem 3's L1 keeps (38)'s pairing (the previous measured state with the input applied
  there).
- Terminal set Π̃ of (27)/(30): ξ̃_N = 0 through lbx_N = ubx_N = 0 on the six error
  coordinates (also ṡ_N = 0 for ``rest``), or a box, or the LQR ellipsoid
  {ξ̃_NᵀPξ̃_N ≤ c} as the OCP's terminal inequality (``lqr``), or none; ṡ keeps its
  forward-motion bounds; s is free.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from problems.integrators import INTEGRATORS
from problems.manifold import feedforward_forces, input_feedforward, path_reference, speed_rate, wrap_angle, zpe_state
from problems.problem import NU, MOMPCProblem, augmented_ode, problem_parts, state_error
from problems.ocp import OCP, Objective
from problems.paths import Path
from problems.presets import ERROR_STATE_NAMES, INPUT_NAMES
from problems.scenario import Scenario

NX = 8  # (x̃, ỹ, ψ̃, ũ, ṽ, r̃, s, ṡ)
NE = 6  # the error coordinates proper


def _zpe(path: Path, s: ca.SX, sdot: ca.SX) -> ca.SX:
    """p_x(s, ṡ) of (9) at any expression s (the path derivatives need a symbol)."""
    s_, sd_ = ca.SX.sym("s"), ca.SX.sym("sdot")
    return ca.Function("zpe", [s_, sd_], [zpe_state(path, s_, sd_)])(s, sdot)


def to_error(path: Path, xi: ca.SX) -> ca.SX:
    """z = T(ξ): the error coordinates (33)-(34) plus (s, ṡ)."""
    x, y, psi, u, v, r, s, sdot = ca.vertsplit(xi)
    p = _zpe(path, s, sdot)
    ex, ey = x - p[0], y - p[1]
    psi_t = -wrap_angle(psi - p[2])
    return ca.vertcat(
        -ca.cos(psi) * ex - ca.sin(psi) * ey,
        ca.sin(psi) * ex - ca.cos(psi) * ey,
        psi_t,
        u - p[3] * ca.cos(psi_t) + p[4] * ca.sin(psi_t),
        v - p[3] * ca.sin(psi_t) - p[4] * ca.cos(psi_t),
        r - p[5],
        s,
        sdot,
    )


def from_error(path: Path, z: ca.SX) -> ca.SX:
    """ξ = T⁻¹(z), ψ in (p_ψ − π, p_ψ + π]; the rotation of (33) is orthogonal, so inverted by its transpose."""
    xt, yt, psi_t, ut, vt, rt, s, sdot = ca.vertsplit(z)
    p = _zpe(path, s, sdot)
    psi = p[2] - psi_t
    c, sn = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(
        p[0] - c * xt + sn * yt,
        p[1] - sn * xt - c * yt,
        psi,
        ut + p[3] * ca.cos(psi_t) - p[4] * ca.sin(psi_t),
        vt + p[3] * ca.sin(psi_t) + p[4] * ca.cos(psi_t),
        rt + p[5],
        s,
        sdot,
    )


def error_control(scenario: Scenario, xi: ca.SX, omega: ca.SX) -> ca.SX:
    """τ̃ = d(ũ, ṽ, r̃)/dt along ξ̇ = (f(x, τ), ṡ, s̈): the error control of (35), by AD.

    (36) states ṽ̃̇ = τ̃; differentiating the map is exact and needs no copy of the
    printed (35) (tests compare it with (35)).
    """
    xs = ca.SX.sym("xi", NX)
    vel_err = to_error(scenario.path, xs)[3:6]
    rate = ca.jtimes(vel_err, xs, augmented_ode(scenario)(xs, omega))
    return ca.substitute(rate, xs, xi)


@dataclass(frozen=True)
class ErrorMOMPCProblem(MOMPCProblem):
    """The Section V problem: the OCP in the error coordinates, the maps to and from ξ."""

    _to_error: ca.Function  # ξ -> z
    _from_error: ca.Function  # z -> ξ
    _kappa: ca.Function  # z -> ω, the local controller of Assumptions 3-4
    _l1: ca.Function  # (z, ω) -> L1 of (38)
    lqr: object | None = None  # problems.terminal.LQRTerminal under terminal = "lqr"

    def augment(self, xi: np.ndarray, vs_prev: float) -> np.ndarray:
        """z_0 = T(ξ) (the path input last applied is not needed: ṡ is a state)."""
        return np.asarray(self._to_error(np.asarray(xi, dtype=float))).ravel()

    def error_state(self, xi: np.ndarray) -> np.ndarray:
        """ξ̃ = (x̃, ỹ, ψ̃, ũ, ṽ, r̃) of the measured ξ."""
        return self.augment(xi, 0.0)[:NE]

    def plant_state(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(self._from_error(np.asarray(z, dtype=float))).ravel()

    def plant_trajectory(self, Z: np.ndarray) -> np.ndarray:
        """ξ_k = T⁻¹(z_k), rows."""
        return np.array([self.plant_state(z) for z in np.asarray(Z)])

    def kappa(self, z: np.ndarray) -> np.ndarray:
        """κ(ξ̃): the manifold's feed-forward thrust at (s, ṡ) with s̈ = 0, clipped to Ω.

        It keeps ξ̃ = 0 exactly where the feed-forward is constant over a step (ṡ = 0,
        lines, circles); elsewhere to O(dt²): see docs/section5.md. Under
        ``terminal = "lqr"`` the LQR law: that thrust minus K ξ̃ (problems/terminal.py).
        """
        return np.clip(np.asarray(self._kappa(np.asarray(z, dtype=float))).ravel(), self.ocp.lbu, self.ocp.ubu)

    def stage_cost_1(self, z: np.ndarray, omega: np.ndarray) -> float:
        """L1(ξ̃, ω̃) of (38) at OCP state z and input ω."""
        return float(self._l1(z, omega))

    def q_epsilon(self) -> np.ndarray:
        """diag(Q_ε) on the six error coordinates: ``Q_eps`` (absolute) if given, else q_eps · Q1."""
        if self.scenario.Q_eps is not None:
            return np.asarray(self.scenario.Q_eps, dtype=float)
        return self.scenario.q_eps * np.asarray(self.scenario.weights.Q1[:NE], dtype=float)

    def theorem3_epsilon(self, z_prev: np.ndarray, omega_prev: np.ndarray, z: np.ndarray) -> float:
        """Theorem 3: ε = L1(ξ̃₋₁,₀, ω̃*₋₁,₀) − ξ̃ᵀ Q_ε ξ̃ (unclamped; the clamps are the controller's)."""
        e = np.asarray(z, dtype=float)[:NE]
        return self.stage_cost_1(z_prev, omega_prev) - float(e @ (self.q_epsilon() * e))


def terminal_set(scenario: Scenario, lbx: np.ndarray, ubx: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(lbx_N, ubx_N) for Π̃: the six error coordinates fixed at 0 (``origin``; ``rest`` also ṡ = 0),
    in a box, or free."""
    if scenario.terminal in ("none", "lqr"):  # lqr: the ellipsoid is the OCP's terminal inequality
        return None, None
    half = np.asarray(scenario.terminal_box, dtype=float) if scenario.terminal == "box" else np.zeros(NE)
    lb, ub = lbx.copy(), ubx.copy()
    lb[:NE], ub[:NE] = -half, half
    if scenario.terminal == "rest":
        # At rest on the manifold κ = 0 keeps ξ̃ = 0 exactly: Assumptions 3-4 hold for J1.
        lb[7] = ub[7] = 0.0
    return lb, ub


def build_error_problem(scenario: Scenario) -> ErrorMOMPCProblem:
    """Compile a ``coordinates = "error"`` scenario: (25) with (33)-(36), (39) and Π̃ (27)/(30)."""
    conv, path, W, N, dt = scenario.conventions, scenario.path, scenario.weights, scenario.horizon, scenario.dt
    one_to_n = conv.stage_range == "1..N"
    z = ca.SX.sym("z", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", 2)
    xi = from_error(path, z)
    xi_next = INTEGRATORS[conv.integrator](augmented_ode(scenario), xi, u, dt)
    dynamics = ca.Function("F", [z, u], [to_error(path, xi_next)], ["z", "u"], ["z_next"])

    tau_t = error_control(scenario, xi, u)  # (38): τ̃ at the state the input starts from
    # 1..N: ω_k is paired with the state ξ_k+1 it produced; τ̃ there, stage-local through h.
    r1 = ca.vertcat(z[:NE], error_control(scenario, xi_next, u) if one_to_n else tau_t)
    # J2 (13b) in the plant coordinates, as in the plain problem under (39).
    if one_to_n:
        s_sym = ca.SX.sym("s")
        sr_in = p[0] + dt * p[1]
        sdr_in = ca.Function("sdot_r", [s_sym], [speed_rate(path, s_sym, scenario.u_ref)])(sr_in)
    else:
        sr_in, sdr_in = p[0], p[1]
    if conv.input_reference == "none":
        u_err = u
    else:
        u_err = u - ca.vertcat(input_feedforward(conv.feedforward, scenario.vehicle, path, sr_in, sdr_in, 0), 0)
    ref2 = path_reference(path, p[0], p[1])
    r2 = ca.vertcat(state_error(xi, ref2), u_err)
    r2_N = state_error(xi, ref2)

    lqr = None
    P1 = np.asarray(W.P1[:NE], dtype=float)
    r1_N, w1_N = z[:NE], P1
    g_N = None
    if scenario.terminal == "lqr":
        from problems.terminal import lqr_terminal

        lqr = lqr_terminal(scenario)
        # E1 = ξ̃ᵀPξ̃ = ‖Lᵀξ̃‖², P = L Lᵀ (a least-squares residual with unit weights).
        r1_N, w1_N = ca.mtimes(ca.DM(np.linalg.cholesky(lqr.P).T), z[:NE]), np.ones(NE)
        if lqr.c <= 0:
            raise ValueError("terminal = \"lqr\": the feed-forward thrust lies on a bound, no admissible level")
        g_N = ca.Function("g_N", [z, p], [ca.bilin(ca.DM(lqr.P / lqr.c), z[:NE], z[:NE]) - 1.0], ["z", "p"], ["g"])

    Q1, R1 = np.asarray(W.Q1[:NE], dtype=float), np.asarray(W.R1[:3], dtype=float)
    Q2, R2, P2 = (np.asarray(a, dtype=float) for a in (W.Q2, W.R2, W.P2))
    stage1, stage2 = np.tile(np.concatenate([Q1, R1]), (N, 1)), np.tile(np.concatenate([Q2, R2]), (N, 1))
    rN1, term1, term2 = r1_N, w1_N, P2
    if one_to_n:  # ξ_0 is fixed: its stage term drops, ξ_N carries Q as well as the terminal weight
        stage1[0, :NE], stage2[0, :len(Q2)] = 0.0, 0.0
        term2 = P2 + Q2
        if lqr is None:
            term1 = P1 + Q1
        else:
            rN1, term1 = ca.vertcat(r1_N, z[:NE]), np.concatenate([w1_N, Q1])
    objectives = (
        Objective("J1", ca.Function("r_J1", [z, u, p], [r1], ["z", "u", "p"], ["r"]), stage1,
                  ca.Function("rN_J1", [z, p], [rN1], ["z", "p"], ["r"]), term1),
        Objective("J2", ca.Function("r_J2", [z, u, p], [r2], ["z", "u", "p"], ["r"]), stage2,
                  ca.Function("rN_J2", [z, p], [r2_N], ["z", "p"], ["r"]), term2),
    )

    fmax = np.asarray(scenario.force_max, dtype=float)
    lbu = np.concatenate([-fmax, [-scenario.sddot_max]])
    ubu = np.concatenate([fmax, [scenario.sddot_max]])
    lbx, ubx = np.full(NX, -np.inf), np.full(NX, np.inf)
    lbx[7], ubx[7] = conv.vs_min, conv.vs_max  # forward motion ṡ ≥ 0 (39)
    lbx_N, ubx_N = terminal_set(scenario, lbx, ubx)
    ocp = OCP(
        N=N, dynamics=dynamics, objectives=objectives, lbu=lbu, ubu=ubu, lbx=lbx, ubx=ubx,
        np_stage=2, state_names=ERROR_STATE_NAMES, input_names=INPUT_NAMES[:3] + ("sddot",),
        lbx_N=lbx_N, ubx_N=ubx_N, terminal_inequality=g_N,
    )

    xs = ca.SX.sym("xi", NX)
    kappa = ca.vertcat(feedforward_forces(scenario.vehicle, path, z[6], z[7], 0), 0)
    if lqr is not None:
        kappa = kappa - ca.vertcat(ca.mtimes(ca.DM(lqr.K), z[:NE]), 0)
    # L1 of (38) with its own pairing and unreduced weights: Theorem 3's ε (the authors' code likewise).
    r1_own = ca.vertcat(z[:NE], tau_t)
    w1_own = np.concatenate([Q1, R1])
    l1 = ca.dot(w1_own * r1_own, r1_own)
    parts = problem_parts(scenario)
    return ErrorMOMPCProblem(
        scenario, ocp, *parts,
        _to_error=ca.Function("T", [xs], [to_error(path, xs)]),
        _from_error=ca.Function("T_inv", [z], [xi]),
        _kappa=ca.Function("kappa", [z], [kappa]),
        _l1=ca.Function("L1", [z, u], [l1]),
        lqr=lqr,
    )
