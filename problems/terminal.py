"""Terminal ingredients of Section V from python-control: the LQR terminal cost and set (``terminal = "lqr"``).

Theorems 2 and 3 need a terminal set Π̃, a terminal cost E and a local controller κ with
E(h̃(ξ̃, κ)) − E(ξ̃) + L(ξ̃, κ) ≤ 0 on Π̃ (Assumptions 3-4, (26)/(29)). The textbook
construction: linearise the discrete error dynamics h̃ of the OCP about the manifold,

    ξ̃⁺ ≈ A ξ̃ + B (τ − u_ff)   at ξ̃ = 0, s = s*, ṡ = ṡ_r(s*), s̈ = 0, τ = u_ff,

u_ff the feed-forward thrust (37) at (s*, ṡ_r(s*)), and the stage cost of J1 (38),
L1 = ‖ξ̃‖²_Q1 + ‖τ̃‖²_R1 with τ̃ ≈ C ξ̃ + D (τ − u_ff), so that L1 ≈ ξ̃ᵀQξ̃ + 2ξ̃ᵀSδτ + δτᵀRδτ with

    Q = Q1 + CᵀR1C,   R = DᵀR1D,   S = CᵀR1D;

then the LQR gain K and the DARE solution P (``control.dlqr`` with the cross term S),
E(ξ̃) = ξ̃ᵀPξ̃, κ(ξ̃) = u_ff − Kξ̃ (s̈ = 0), and the terminal set the largest sublevel set
{ξ̃ᵀPξ̃ ≤ c} on which κ stays within the thrust box:

    c = min_i m_i² / (k_iᵀ P⁻¹ k_i),   m_i = min(ub_i − u_ff,i, u_ff,i − lb_i),

k_iᵀ the rows of K (the maximum of k_iᵀξ̃ over the ellipsoid is √(c k_iᵀP⁻¹k_i)). For the
linearisation the set is invariant under κ and the decrease condition holds with
equality of the DARE: V(ξ̃⁺) − V(ξ̃) = −ξ̃ᵀ(Q − SR⁻¹Sᵀ + (K − R⁻¹Sᵀ)ᵀR(K − R⁻¹Sᵀ))ξ̃ ≤ 0.

Choices (docs/section5.md): ṡ is held at ṡ_r (s̈ = 0), so the LQR state is the six error
coordinates and its input the three thrusts; the linearisation point is one path point,
s* = the scenario's initial s (on a path of varying curvature the ingredients are exact
at s* only; ``lqr_terminal(scenario, s)`` gives them anywhere); the stage cost is paired as
in (38), τ̃ at the state the input starts from.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import control
import numpy as np

from problems.manifold import feedforward_forces, speed_rate
from problems.scenario import Scenario

NE = 6  # the error coordinates (x̃, ỹ, ψ̃, ũ, ṽ, r̃)
NT = 3  # the thrusts (F_u, F_v, F_r)


@dataclass(frozen=True)
class LQRTerminal:
    """The LQR terminal ingredients at one manifold point (module docstring)."""

    s: float  # linearisation point s*
    sdot: float  # ṡ_r(s*)
    u_ff: np.ndarray  # (3,) the feed-forward thrust (37) at (s*, ṡ_r(s*))
    A: np.ndarray  # (6, 6) ∂ξ̃⁺/∂ξ̃
    B: np.ndarray  # (6, 3) ∂ξ̃⁺/∂τ
    Q: np.ndarray  # (6, 6) LQR state weight Q1 + CᵀR1C
    R: np.ndarray  # (3, 3) LQR input weight DᵀR1D
    S: np.ndarray  # (6, 3) cross weight CᵀR1D
    K: np.ndarray  # (3, 6) κ(ξ̃) = u_ff − Kξ̃
    P: np.ndarray  # (6, 6) the DARE solution: terminal cost ξ̃ᵀPξ̃
    c: float  # the terminal set {ξ̃ᵀPξ̃ ≤ c}
    lb: np.ndarray  # (3,) thrust bounds
    ub: np.ndarray

    def kappa(self, e: np.ndarray) -> np.ndarray:
        """The LQR law u_ff − Kξ̃ (thrusts) at error state ξ̃ (6,)."""
        return self.u_ff - self.K @ np.asarray(e, dtype=float)

    def level(self, e: np.ndarray) -> float:
        """ξ̃ᵀPξ̃."""
        e = np.asarray(e, dtype=float)
        return float(e @ self.P @ e)


def dare_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray,
                  P: np.ndarray) -> float:
    """‖AᵀPA − P − (AᵀPB + S)(R + BᵀPB)⁻¹(BᵀPA + Sᵀ) + Q‖_max / max(1, ‖P‖_max)."""
    G = A.T @ P @ B + S
    res = A.T @ P @ A - P - G @ np.linalg.solve(R + B.T @ P @ B, G.T) + Q
    return float(np.max(np.abs(res)) / max(1.0, np.max(np.abs(P))))


def largest_level(K: np.ndarray, P: np.ndarray, u_ff: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float:
    """The largest c with u_ff − Kξ̃ in [lb, ub] for every ξ̃ᵀPξ̃ ≤ c (0 when u_ff is on a bound)."""
    margin = np.minimum(ub - u_ff, u_ff - lb)
    if np.any(margin <= 0):
        return 0.0
    P_inv = np.linalg.inv(P)
    spread = np.einsum("ij,jk,ik->i", K, P_inv, K)  # k_iᵀ P⁻¹ k_i
    return float(np.min(margin**2 / spread))


def lqr_ingredients(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray,
                    u_ff: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(K, P, c): ``control.dlqr`` with the cross term, and the largest admissible level (module docstring)."""
    K, P, _ = control.dlqr(A, B, Q, R, S)
    K, P = np.asarray(K, dtype=float), np.asarray(P, dtype=float)
    P = 0.5 * (P + P.T)
    return K, P, largest_level(K, P, u_ff, lb, ub)


def linearise_error_dynamics(scenario: Scenario, s: float | None = None) -> dict[str, np.ndarray | float]:
    """A, B, C, D and the point (s*, ṡ_r(s*), u_ff) of the OCP's discrete error dynamics h̃ and of τ̃.

    h̃ is the map the OCP solves (problems/error_dynamics.py: T ∘ h ∘ T⁻¹, the scenario's
    integrator at dt); the derivatives come by AD at z* = (0, …, 0, s*, ṡ_r(s*)),
    ω* = (u_ff, 0).
    """
    from problems.error_dynamics import NX, error_control, from_error, to_error
    from problems.integrators import INTEGRATORS
    from problems.problem import NU, augmented_ode

    path = scenario.path
    s_star = scenario.initial_s if s is None else float(s)
    s_sym, sd_sym = ca.SX.sym("s"), ca.SX.sym("sdot")
    sdot = float(ca.Function("sdr", [s_sym], [speed_rate(path, s_sym, scenario.u_ref)])(s_star))
    u_ff = np.asarray(ca.Function("uff", [s_sym, sd_sym], [feedforward_forces(scenario.vehicle, path, s_sym, sd_sym)])(
        s_star, sdot)).ravel()
    z, u = ca.SX.sym("z", NX), ca.SX.sym("u", NU)
    xi = from_error(path, z)
    z_next = to_error(path, INTEGRATORS[scenario.conventions.integrator](augmented_ode(scenario), xi, u, scenario.dt))
    tau_t = error_control(scenario, xi, u)
    jac = ca.Function("lin_error", [z, u], [ca.jacobian(z_next[:NE], z[:NE]), ca.jacobian(z_next[:NE], u[:NT]),
                                      ca.jacobian(tau_t, z[:NE]), ca.jacobian(tau_t, u[:NT]), z_next, tau_t])
    z_star = np.concatenate([np.zeros(NE), [s_star, sdot]])
    u_star = np.concatenate([u_ff, [0.0]])
    A, B, C, D, z_plus, tau0 = (np.asarray(v) for v in jac(z_star, u_star))
    return {"A": A, "B": B, "C": C, "D": D, "s": s_star, "sdot": sdot, "u_ff": u_ff,
            "drift": np.asarray(z_plus).ravel()[:NE], "tau0": np.asarray(tau0).ravel()}


def lqr_terminal(scenario: Scenario, s: float | None = None) -> LQRTerminal:
    """The LQR terminal ingredients of J1 at the manifold point s (the scenario's initial s by default)."""
    lin = linearise_error_dynamics(scenario, s)
    W = scenario.weights
    Q1 = np.diag(np.asarray(W.Q1[:NE], dtype=float))
    R1 = np.diag(np.asarray(W.R1[:NT], dtype=float))
    C, D = lin["C"], lin["D"]
    Q, R, S = Q1 + C.T @ R1 @ C, D.T @ R1 @ D, C.T @ R1 @ D
    Q = 0.5 * (Q + Q.T)
    fmax = np.asarray(scenario.force_max, dtype=float)
    K, P, c = lqr_ingredients(lin["A"], lin["B"], Q, R, S, lin["u_ff"], -fmax, fmax)
    return LQRTerminal(s=lin["s"], sdot=lin["sdot"], u_ff=lin["u_ff"], A=lin["A"], B=lin["B"], Q=Q, R=R, S=S,
                       K=K, P=P, c=c, lb=-fmax, ub=fmax)
