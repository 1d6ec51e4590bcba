"""The Falcon 3-DOF vehicle model, equations (1)-(2) of the paper.

Erratum (docs/paper.md, item 1): the third line of (2) prints the denominators as
``M_v̇``; the yaw inertia ``M_ṙ`` is meant (as in (35)), and it is used here.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import casadi as ca

from problems.errors import ScenarioError
from problems.validate import choice, number


@dataclass(frozen=True)
class Vehicle:
    """Inertia and hydrodynamic coefficients of the planar model (2).

    Default preset ``falcon``: the identified Saab SeaEye Falcon model used by the
    same authors' Falcon studies (their 2018 IEEE TIE paper on Lyapunov-based MPC
    trajectory tracking) and by their published code: m = 116 kg, I_z = 13.1 kg·m²,
    added masses -167.6 kg, -477.2 kg, -15.9 kg·m², hence the values below.
    """

    M_u: float = 283.6  # M_u̇ [kg]
    M_v: float = 593.2  # M_v̇ [kg]
    M_r: float = 29.0  # M_ṙ [kg·m²]
    X_u: float = 26.9  # linear surge damping [kg/s]
    Y_v: float = 35.8  # linear sway damping [kg/s]
    N_r: float = 3.5  # linear yaw damping [kg·m²/s]
    D_u: float = 241.3  # quadratic surge damping [kg/m]
    D_v: float = 503.8  # quadratic sway damping [kg/m]
    D_r: float = 76.9  # quadratic yaw damping [kg·m²]


VEHICLE_PRESETS: dict[str, Vehicle] = {"falcon": Vehicle()}
VEHICLE_KEYS = tuple(f.name for f in fields(Vehicle))


def make_vehicle(spec: dict) -> Vehicle:
    """Build a vehicle from the ``[vehicle]`` table: a ``preset`` plus overrides."""
    spec = dict(spec)
    name = choice("vehicle.preset", spec.pop("preset", "falcon"), tuple(VEHICLE_PRESETS))
    overrides = {}
    for key, value in spec.items():
        if key not in VEHICLE_KEYS:
            raise ScenarioError(f"vehicle.{key}", "unknown key")
        overrides[key] = number(f"vehicle.{key}", value, positive=True)
    return replace(VEHICLE_PRESETS[name], **overrides)


def vehicle_ode(vehicle: Vehicle, x: ca.SX, tau: ca.SX) -> ca.SX:
    """ẋ = f(x, τ) of (1)-(2), x = (x, y, ψ, u, v, r), τ = (F_u, F_v, F_r)."""
    V = vehicle
    _, _, psi, u, v, r = ca.vertsplit(x)
    F_u, F_v, F_r = ca.vertsplit(tau)
    return ca.vertcat(
        u * ca.cos(psi) - v * ca.sin(psi),
        u * ca.sin(psi) + v * ca.cos(psi),
        r,
        (V.M_v * v * r - V.X_u * u - V.D_u * u * ca.fabs(u) + F_u) / V.M_u,
        (-V.M_u * u * r - V.Y_v * v - V.D_v * v * ca.fabs(v) + F_v) / V.M_v,
        ((V.M_u - V.M_v) * u * v - V.N_r * r - V.D_r * r * ca.fabs(r) + F_r) / V.M_r,
    )


def inverse_dynamics(vehicle: Vehicle, nu: ca.SX, nu_dot: ca.SX) -> ca.SX:
    """τ that produces body acceleration ν̇ at body velocity ν: (2) solved for τ, as in (37)."""
    V = vehicle
    u, v, r = ca.vertsplit(nu)
    du, dv, dr = ca.vertsplit(nu_dot)
    return ca.vertcat(
        V.M_u * du - V.M_v * v * r + V.X_u * u + V.D_u * u * ca.fabs(u),
        V.M_v * dv + V.M_u * u * r + V.Y_v * v + V.D_v * v * ca.fabs(v),
        V.M_r * dr - (V.M_u - V.M_v) * u * v + V.N_r * r + V.D_r * r * ca.fabs(r),
    )
