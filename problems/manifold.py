"""The ZPE manifold (9a)-(9b), the speed assignment (40) and the manifold's inverse dynamics (37).

Two feed-forward input references ω_ref (the switch ``feedforward``, docs/paper.md):
``full``, every term of (37) (:func:`feedforward_forces`), and ``code``, the reduced
form of the authors' published code (:func:`code_feedforward_forces`).

All derivatives of the path come by AD (docs/paper.md, item 8: the printed formulas
for ṗ_u and ṗ_r are garbled, so none is copied).
"""

from __future__ import annotations

import casadi as ca

from problems.paths import Path, path_derivatives
from problems.vehicle import Vehicle, inverse_dynamics


def wrap_angle(angle: ca.SX) -> ca.SX:
    """Angle wrapped to (-π, π] smoothly in the interior, so derivatives are 1."""
    return ca.atan2(ca.sin(angle), ca.cos(angle))


def zpe_state(path: Path, s: ca.SX, sdot: ca.SX) -> ca.SX:
    """p_x(s, ṡ) of (9a)-(9b): (p_x, p_y, p_ψ, p_u, p_v, p_r), the surge tangent to the path."""
    p, dp, ddp, _ = path_derivatives(path, s)
    speed2 = dp[0] ** 2 + dp[1] ** 2
    return ca.vertcat(
        p[0],
        p[1],
        ca.atan2(dp[1], dp[0]),
        ca.sqrt(speed2) * sdot,
        0,
        (dp[0] * ddp[1] - dp[1] * ddp[0]) / speed2 * sdot,
    )


def path_reference(path: Path, s: ca.SX, sdot: ca.SX) -> ca.SX:
    """ξ_p = col(p_x(s, ṡ), s): the 7-vector reference of J1 (13a) and, at s_r, of J2 (13b)."""
    return ca.vertcat(zpe_state(path, s, sdot), s)


def speed_rate(path: Path, s: ca.SX, u_ref: float) -> ca.SX:
    """ṡ_r = u_r (p_x'² + p_y'²)^(-1/2), equation (40)."""
    _, dp, _, _ = path_derivatives(path, s)
    return u_ref / ca.sqrt(dp[0] ** 2 + dp[1] ** 2)


def feedforward_forces(vehicle: Vehicle, path: Path, s: ca.SX, sdot: ca.SX, sddot: ca.SX = 0) -> ca.SX:
    """Thrust that holds the vehicle on the manifold moving with ṡ, s̈.

    The inverse dynamics (37) along ν_p = (p_u, p_v, p_r) with
    ν̇_p = ∂ν_p/∂s · ṡ + ∂ν_p/∂ṡ · s̈ (s̈ = 0 under the path dynamics (10)): the
    damping, Coriolis and acceleration terms all kept.
    """
    s_sym, sdot_sym, sddot_sym = ca.SX.sym("s"), ca.SX.sym("sdot"), ca.SX.sym("sddot")
    nu_p = zpe_state(path, s_sym, sdot_sym)[3:6]
    nu_dot = ca.jacobian(nu_p, s_sym) * sdot_sym + ca.jacobian(nu_p, sdot_sym) * sddot_sym
    tau = ca.Function("tau_ff", [s_sym, sdot_sym, sddot_sym], [inverse_dynamics(vehicle, nu_p, nu_dot)])
    return tau(s, sdot, sddot)


def code_feedforward_forces(vehicle: Vehicle, path: Path, s: ca.SX, sdot: ca.SX) -> ca.SX:
    """The authors' code's reduced ω_ref (``feedforward = "code"``): (37) without its acceleration terms.

    F_u = X_u p_u + D_u p_u|p_u|,  F_v = M_u̇ p_u p_r,  F_r = N_r p_r + D_r p_r|p_r|,
    with (p_u, p_r) of the manifold (9) at (s, ṡ). Against :func:`feedforward_forces`
    (p_v = 0 on the manifold): F_v is the same, F_u lacks M_u̇ ṗ_u and F_r lacks M_ṙ ṗ_r
    (the path acceleration s̈ therefore never enters).
    """
    V = vehicle
    s_sym, sdot_sym = ca.SX.sym("s"), ca.SX.sym("sdot")
    nu_p = zpe_state(path, s_sym, sdot_sym)
    p_u, p_r = nu_p[3], nu_p[5]
    tau = ca.vertcat(V.X_u * p_u + V.D_u * p_u * ca.fabs(p_u),
                     V.M_u * p_u * p_r,
                     V.N_r * p_r + V.D_r * p_r * ca.fabs(p_r))
    return ca.Function("tau_ff_code", [s_sym, sdot_sym], [tau])(s, sdot)


FEEDFORWARDS = ("full", "code")


def input_feedforward(kind: str, vehicle: Vehicle, path: Path, s: ca.SX, sdot: ca.SX, sddot: ca.SX = 0) -> ca.SX:
    """The thrust part of ω_ref under the switch ``feedforward``: ``full`` (37) or the code's ``code``."""
    if kind == "code":
        return code_feedforward_forces(vehicle, path, s, sdot)
    return feedforward_forces(vehicle, path, s, sdot, sddot)
