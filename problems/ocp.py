"""The backend-neutral, stage-wise optimal control problem that every solver consumes.

    minimise   Σ_i c_i J_i(Z, U)
    subject to z_0 = x̂,  z_{k+1} = F(z_k, u_k)            k = 0 … N−1
               lbu ≤ u_k ≤ ubu,  lbx ≤ z_k ≤ ubx          (state bounds for k = 1 … N−1)
               lbx_N ≤ z_N ≤ ubx_N                       (terminal set; lbx, ubx unless given)
               g_N(z_N, p_N) ≤ 0                          (optional terminal inequality, e.g. an ellipsoid)
               J_j(Z, U) ≤ δ_j                            for the constrained objectives j

with weighted least-squares objectives

    J_i = Σ_{k=0}^{N−1} r_i(z_k, u_k, p_k)ᵀ diag(W_i,k) r_i(z_k, u_k, p_k)
          + r_i,N(z_N, p_N)ᵀ diag(W_i,N) r_i,N(z_N, p_N).

Every function couples one stage only, so the Lagrangian Hessian is block-banded and
structure-exploiting solvers (Riccati, HPIPM, FATROP) can use it as it is. Nothing
here knows what the states mean; the problem side fills it in.

The terminal inequality ``terminal_inequality`` (None unless the problem needs one) is a
function (z_N, p_N) -> g of ``n_terminal_inequality`` entries, imposed as g ≤ 0 at the
last node only: a terminal set that is not a box, e.g. the LQR sublevel set
{ξ̃ᵀPξ̃ ≤ c} of ``terminal = "lqr"`` (problems/terminal.py), written g = ξ̃ᵀ(P/c)ξ̃ − 1.
A backend that cannot impose it must not ignore it: its solve returns success=False
with the status "unsupported: terminal inequality". IPOPT adds it as constraint rows
(upper bound 0); bench/kkt.py checks it (feasibility, multipliers ≥ 0 by NNLS,
complementarity).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class Objective:
    """One weighted least-squares objective J_i."""

    name: str
    stage_residual: ca.Function  # (z, u, p) -> r,  nr entries
    stage_weight: np.ndarray  # (N, nr): diagonal weights per stage
    terminal_residual: ca.Function  # (z, p) -> r_N
    terminal_weight: np.ndarray  # (nr_N,)


@dataclass(frozen=True, eq=False)
class OCP:
    """Dimensions, dynamics, objectives and bounds of one horizon (hashed by identity: caches key on it)."""

    N: int
    dynamics: ca.Function  # (z, u) -> z_next
    objectives: tuple[Objective, ...]
    lbu: np.ndarray
    ubu: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    np_stage: int  # parameters per stage node, p_0 … p_N
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    lbx_N: np.ndarray | None = None  # terminal-state bounds, e.g. a terminal constraint z_N = 0
    ubx_N: np.ndarray | None = None
    terminal_inequality: ca.Function | None = None  # (z_N, p_N) -> g, imposed as g ≤ 0 (module docstring)

    @property
    def n_terminal_inequality(self) -> int:
        """Entries of g_N (0 without a terminal inequality)."""
        return 0 if self.terminal_inequality is None else self.terminal_inequality.size1_out(0)

    @property
    def terminal_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lbx_N, ubx_N): the bounds on z_N."""
        return (self.lbx if self.lbx_N is None else self.lbx_N, self.ubx if self.ubx_N is None else self.ubx_N)

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on (z_1, …, z_N) stacked stage by stage: (N·nx,) each."""
        lbN, ubN = self.terminal_bounds
        return (np.concatenate([np.tile(self.lbx, self.N - 1), lbN]),
                np.concatenate([np.tile(self.ubx, self.N - 1), ubN]))

    @property
    def nx(self) -> int:
        return self.dynamics.size1_in(0)

    @property
    def nu(self) -> int:
        return self.dynamics.size1_in(1)

    def objective_expressions(self, Z: ca.SX, U: ca.SX, P: ca.SX) -> list[ca.SX]:
        """J_i as expressions of Z (nx × N+1), U (nu × N), P (np × N+1), columns per stage."""
        values = []
        for obj in self.objectives:
            J = 0
            for k in range(self.N):
                r = obj.stage_residual(Z[:, k], U[:, k], P[:, k])
                J += ca.dot(obj.stage_weight[k] * r, r)
            r = obj.terminal_residual(Z[:, self.N], P[:, self.N])
            values.append(J + ca.dot(obj.terminal_weight * r, r))
        return values

    def evaluate(self, Z: np.ndarray, U: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Numeric (J_1, J_2, …) for Z (N+1, nx), U (N, nu), P (N+1, np), rows per stage."""
        return np.asarray(self._objective_function(Z.T, U.T, P.T)).ravel()

    def rollout(self, z0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States (N+1, nx) from z0 under inputs U (N, nu)."""
        Z = [np.asarray(z0, dtype=float)]
        for u in U:
            Z.append(np.asarray(self.dynamics(Z[-1], u)).ravel())
        return np.array(Z)

    @cached_property
    def _objective_function(self) -> ca.Function:
        Z = ca.SX.sym("Z", self.nx, self.N + 1)
        U = ca.SX.sym("U", self.nu, self.N)
        P = ca.SX.sym("P", self.np_stage, self.N + 1)
        return ca.Function("J", [Z, U, P], [ca.vertcat(*self.objective_expressions(Z, U, P))])


@dataclass(frozen=True)
class Scalarization:
    """Which combination of objectives a solve minimises, and which it bounds.

    WS (14): weights (α, 1−α), no bounds.  LO stage 1 (18a): weights (1, 0).
    LO stage 2 (18b) with (20): weights (0, 1), bounds ((0, δ),) i.e. J_1 ≤ δ.
    """

    weights: tuple[float, ...]
    bounds: tuple[tuple[int, float], ...] = ()


@dataclass(frozen=True)
class Guess:
    """A starting point: primal (Z, U) and, where known, the multipliers of a previous solve."""

    Z: np.ndarray  # (N+1, nx)
    U: np.ndarray  # (N, nu)
    lam_dyn: np.ndarray | None = None  # (N+1, nx): of z_0 = x̂ and of the N dynamics constraints
    lam_u: np.ndarray | None = None  # (N, nu): bound multipliers, >0 at the upper bound
    lam_z: np.ndarray | None = None  # (N+1, nx)
    nu: np.ndarray | None = None  # multipliers of the objective bounds

    def shifted(self) -> "Guess":
        """The plan shifted by one stage, the last stage repeated (warm start)."""

        def shift(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else np.concatenate([a[1:], a[-1:]], axis=0)

        return Guess(shift(self.Z), shift(self.U), shift(self.lam_dyn), shift(self.lam_u), shift(self.lam_z), self.nu)
