"""The simulated plant of the closed loop, separate from the controller's model.

By default it integrates the same discretisation h as the controller, for the
augmented state ξ = (x, s) with the applied v_s. Studies may give it other vehicle
parameters, another integrator with sub-steps, or an ocean current (a constant
inertial-frame drift of the position).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from problems.integrators import INTEGRATORS
from problems.scenario import Scenario
from problems.vehicle import Vehicle, vehicle_ode


class Plant:
    """ξ⁺ = plant(ξ, ω) over one sampling period dt."""

    def __init__(
        self,
        scenario: Scenario,
        vehicle: Vehicle | None = None,
        integrator: str | None = None,
        substeps: int = 1,
        current: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        vehicle = vehicle or scenario.vehicle
        step = INTEGRATORS[integrator or scenario.conventions.integrator]
        drift = ca.DM([current[0], current[1], 0, 0, 0, 0])

        def ode(xi: ca.SX, omega: ca.SX) -> ca.SX:
            return ca.vertcat(vehicle_ode(vehicle, xi[:6], omega[:3]) + drift, omega[3])

        xi = ca.SX.sym("xi", 7)
        omega = ca.SX.sym("omega", 4)
        h = scenario.dt / substeps
        x = xi
        for _ in range(substeps):
            x = step(ode, x, omega, h)
        self._step = ca.Function("plant", [xi, omega], [x])

    def step(self, xi: np.ndarray, omega: np.ndarray) -> np.ndarray:
        return np.asarray(self._step(xi, omega)).ravel()
