"""Discretisations h of the continuous-time augmented model (docs/paper.md, item 3).

The paper leaves f_d unspecified. Every backend solves the discrete-time problem
built with one of these maps, so their answers are comparable number for number.
"""

from __future__ import annotations

from typing import Callable

import casadi as ca

Ode = Callable[[ca.SX, ca.SX], ca.SX]


def rk4(ode: Ode, x: ca.SX, u: ca.SX, dt: float) -> ca.SX:
    """Classical fixed-step Runge-Kutta 4 over one step dt, input held constant."""
    k1 = ode(x, u)
    k2 = ode(x + dt / 2 * k1, u)
    k3 = ode(x + dt / 2 * k2, u)
    k4 = ode(x + dt * k3, u)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def euler(ode: Ode, x: ca.SX, u: ca.SX, dt: float) -> ca.SX:
    """Forward Euler over one step dt (the authors' published code)."""
    return x + dt * ode(x, u)


INTEGRATORS: dict[str, Callable[[Ode, ca.SX, ca.SX, float], ca.SX]] = {"rk4": rk4, "euler": euler}
