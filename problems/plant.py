"""The simulated plant of the closed loop, separate from the controller's model.

By default it integrates the same discretisation h as the controller, for the
augmented state ξ = (x, s) (and ṡ under the path dynamics (39)) with the applied
path input. Studies may give it other vehicle
parameters, another integrator with sub-steps, or an ocean current (a constant
inertial-frame drift of the position).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from problems.integrators import INTEGRATORS
from problems.problem import augmented_ode, state_size
from problems.scenario import Scenario
from problems.vehicle import Vehicle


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
        ode = augmented_ode(scenario, vehicle, ca.DM([current[0], current[1], 0, 0, 0, 0]))
        step = INTEGRATORS[integrator or scenario.conventions.integrator]
        xi = ca.SX.sym("xi", state_size(scenario))
        omega = ca.SX.sym("omega", 4)
        h = scenario.dt / substeps
        x = xi
        for _ in range(substeps):
            x = step(ode, x, omega, h)
        self._step = ca.Function("plant", [xi, omega], [x])

    def step(self, xi: np.ndarray, omega: np.ndarray) -> np.ndarray:
        return np.asarray(self._step(xi, omega)).ravel()
