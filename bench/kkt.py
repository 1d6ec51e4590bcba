"""KKT residuals computed from the problem, independent of any solver's own report.

The dynamics are eliminated (single shooting from z_0 = x̂), so the KKT conditions of

    min_U Σ c_i J_i(U)  s.t.  lbu ≤ u_k ≤ ubu,  J_j(U) ≤ δ_j

reduce to the projected gradient of the Lagrangian ∇L = Σ c_i ∇J_i + Σ ν_j ∇J_j (the
bound multipliers are its signed components at active bounds), plus feasibility and
complementarity of the objective bounds. Stationarity is measured by the natural
residual ‖U − Π(U − ∇L)‖∞, Π the projection onto the input box: it needs no
threshold for "active", and it is zero exactly at a KKT point. State bounds
lbx ≤ z_k ≤ ubx (k ≥ 1, the terminal set at k = N) are general constraints of U: their multipliers μ ≥ 0 are
estimated by non-negative least squares on the components of ∇L that no input
bound holds, over the state bounds active within ``active_tol``; the multipliers ν of
the objective bounds likewise when they are not given, so that a solver's ν can be
checked against the problem's. The optional terminal inequality g_N(z_N, p_N) ≤ 0 of the
OCP (problems/ocp.py) is treated like the state bounds: its violation is reported
(``terminal_violation``), its rows active within ``active_tol`` (or violated) get
multipliers by the same least squares, and their complementarity is checked.
Gradients come by AD of the rollout.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.optimize import nnls

from problems.ocp import OCP, Scalarization
from solvers.compiled import per_ocp


@dataclass
class KKTReport:
    stationarity: float  # ‖U − Π(U − ∇L)‖∞ / max(1, ‖∇f‖∞)
    bound_violation: float  # max violation of the input bounds
    constraint_violation: float  # max_j max(0, J_j − δ_j) / max(1, |δ_j|)
    complementarity: float  # max |ν_j (J_j − δ_j)|, |μ_i gap_i| over max(1, |f|)
    dual_feasibility: float  # max(0, −min ν_j)
    gradient_norm: float  # ‖∇f‖∞
    state_violation: float  # max violation of the state bounds
    nu: np.ndarray  # the objective-bound multipliers used: given, or estimated from the problem
    terminal_violation: float = 0.0  # max(0, g_N): the terminal inequality, when the OCP has one

    @property
    def worst(self) -> float:
        return max(self.stationarity, self.bound_violation, self.constraint_violation,
                   self.complementarity, self.dual_feasibility, self.state_violation, self.terminal_violation)


def _gradient_function(N: int, nx: int, nu: int, n_p: int, dynamics, objective_expressions,
                       terminal_inequality=None) -> ca.Function:
    Us = ca.SX.sym("U", nu, N)
    z0 = ca.SX.sym("z0", nx)
    Ps = ca.SX.sym("P", n_p, N + 1)
    Z = [z0]
    for k in range(N):
        Z.append(dynamics(Z[-1], Us[:, k]))
    J = ca.vertcat(*objective_expressions(ca.horzcat(*Z), Us, Ps))
    states = ca.vertcat(*Z[1:])
    g = ca.SX(0, 1) if terminal_inequality is None else terminal_inequality(Z[-1], Ps[:, N])
    return ca.Function("grad", [z0, Us, Ps], [J, ca.jacobian(J, ca.vec(Us)), states, ca.jacobian(states, ca.vec(Us)),
                                               g, ca.jacobian(g, ca.vec(Us))])


def objective_gradients(ocp: OCP, x0: np.ndarray, P: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, ...]:
    """(J_i(U), ∇_U J_i(U), z_1 … z_N, ∂(z_1 … z_N)/∂U, g_N, ∂g_N/∂U), U flattened stage by stage.

    g_N is the OCP's terminal inequality at z_N(U) (empty without one).
    """
    fun = per_ocp(ocp, "kkt-gradients", lambda: _gradient_function(
        ocp.N, ocp.nx, ocp.nu, ocp.np_stage, ocp.dynamics, ocp.objective_expressions, ocp.terminal_inequality))
    return tuple(np.asarray(v) for v in fun(x0, U.T, P.T))


OBJECTIVE_ACTIVE_RTOL = 1e-9  # J_j within this of δ_j (relative) counts as active when ν is estimated


def _near(values: np.ndarray, bounds: np.ndarray, tol: float) -> np.ndarray:
    """Which values lie within tol·max(1, |bound|) of a finite bound."""
    finite = np.isfinite(bounds)
    b = np.where(finite, bounds, 0.0)
    return finite & (np.abs(values - b) <= tol * np.maximum(1.0, np.abs(b)))


def kkt_report(
    ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, U: np.ndarray,
    nu: np.ndarray | None = None, active_tol: float = 1e-6,
) -> KKTReport:
    """KKT residuals of ``scal`` at inputs U.

    ν, the multipliers of the objective bounds, are taken as given (to check a
    solver's ν) or, with ``nu=None``, estimated from the problem like the
    state-bound multipliers (``KKTReport.nu``).
    """
    J, G, Zs, dZ, gN, dgN = objective_gradients(ocp, x0, P, U)
    J, gN = J.ravel(), gN.ravel()
    dgN = dgN.reshape(len(gN), U.size)
    grad_f = np.asarray(scal.weights, dtype=float) @ G
    grad_L = grad_f.copy()
    u, zs = U.ravel(), Zs.ravel()
    lb, ub = np.tile(ocp.lbu, ocp.N), np.tile(ocp.ubu, ocp.N)
    lbx, ubx = ocp.state_bounds()
    deltas = np.array([d for _, d in scal.bounds])
    J_bounded = np.array([J[j] for j, _ in scal.bounds])
    # Constraints c(U) ≤ 0 whose multipliers are estimated: active objective bounds (when ν is not
    # given) and active state bounds, with gradients ∇J_j and ∓∂z/∂U.
    rows, gaps, n_obj_rows = [], [], 0
    if nu is None:
        # Much tighter than the pass threshold: a bound held slack must not count as active.
        obj_active = _near(J_bounded, deltas, OBJECTIVE_ACTIVE_RTOL) | (J_bounded > deltas)
        rows += [G[j] for (j, _), on in zip(scal.bounds, obj_active) if on]
        gaps += [J[j] - d for (j, d), on in zip(scal.bounds, obj_active) if on]
        n_obj_rows = len(rows)
    else:
        nu = np.asarray(nu, dtype=float)
        grad_L += nu @ G[[j for j, _ in scal.bounds]] if len(nu) else 0.0
    for sign, bound in ((-1.0, lbx), (1.0, ubx)):
        for i in np.nonzero(_near(zs, bound, active_tol))[0]:
            rows.append(sign * dZ[i])
            gaps.append(zs[i] - bound[i])
    # The terminal inequality g_N ≤ 0: rows active within active_tol, or violated.
    for i in np.nonzero(_near(gN, np.zeros_like(gN), active_tol) | (gN > 0))[0]:
        rows.append(dgN[i])
        gaps.append(gN[i])
    mult = np.zeros(len(rows))
    if rows:
        A = np.array(rows)
        free = ~(_near(u, lb, active_tol) | _near(u, ub, active_tol))  # components no input bound holds
        mult, _ = nnls(A[:, free].T, -grad_L[free])
        grad_L = grad_L + A.T @ mult
    if nu is None:
        nu = np.zeros(len(scal.bounds))
        nu[np.nonzero(obj_active)[0]] = mult[:n_obj_rows]
    scale = np.maximum(1.0, np.abs(deltas))
    natural = u - np.clip(u - grad_L, lb, ub)
    gnorm = float(np.max(np.abs(grad_f)))
    # Complementarity in objective units, relative to the objective: ν_j (J_j − δ_j), μ_i gap_i.
    f_scale = max(1.0, abs(float(np.dot(scal.weights, J))))
    products = np.concatenate([nu * (J_bounded - deltas), mult[n_obj_rows:] * np.array(gaps[n_obj_rows:])])
    return KKTReport(
        stationarity=float(np.max(np.abs(natural))) / max(1.0, gnorm),
        bound_violation=float(max(0.0, np.max(lb - u), np.max(u - ub))),
        constraint_violation=float(np.max(np.maximum(0.0, J_bounded - deltas) / scale, initial=0.0)),
        complementarity=float(np.max(np.abs(products), initial=0.0)) / f_scale,
        dual_feasibility=float(max(0.0, -np.min(nu, initial=0.0))),
        gradient_norm=gnorm,
        state_violation=float(max(0.0, np.max(lbx - zs), np.max(zs - ubx))),
        nu=nu,
        terminal_violation=float(np.max(np.maximum(0.0, gN), initial=0.0)),
    )
