"""The uniform result every backend returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from problems.ocp import OCP, Guess


@dataclass
class SolveResult:
    """One solve of one scalarised problem (a WS solve, or one LO stage)."""

    solver: str
    status: str  # the backend's own status word
    success: bool
    Z: np.ndarray  # (N+1, nx) states
    U: np.ndarray  # (N, nu) inputs
    J: np.ndarray  # (n_objectives,) J_i at (Z, U)
    objective: float  # Σ c_i J_i
    iterations: int
    solve_time_s: float  # wall time of the solver call
    lam_dyn: np.ndarray  # (N+1, nx) multipliers of z_0 = x̂ and of the dynamics
    lam_u: np.ndarray  # (N, nu) input-bound multipliers, > 0 at the upper bound, < 0 at the lower
    lam_z: np.ndarray  # (N+1, nx) state-bound multipliers
    nu: np.ndarray  # multipliers of the objective bounds J_j ≤ δ_j, ≥ 0, in L = f + ν (J_j − δ_j)
    # Backend-specific numbers (floats), e.g. a time breakdown or a stationarity residual;
    # the closed loop logs them per step as stat_<key>.
    stats: dict[str, float] = field(default_factory=dict)

    @classmethod
    def failure(cls, solver: str, ocp: OCP, guess: Guess, status: str, solve_time_s: float = 0.0) -> "SolveResult":
        """A solve that produced no iterate: the guess returned, objectives NaN, multipliers zero."""
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        return cls(solver, status, False, guess.Z, guess.U, np.full(len(ocp.objectives), np.nan), float("nan"),
                   0, solve_time_s, np.zeros((N + 1, nx)), np.zeros((N, nu)), np.zeros((N + 1, nx)), np.array([]))

    def as_guess(self) -> Guess:
        return Guess(self.Z, self.U, self.lam_dyn, self.lam_u, self.lam_z, self.nu)
