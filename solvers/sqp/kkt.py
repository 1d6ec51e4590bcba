"""Termination of the SQP: the KKT residual, scaled like IPOPT's, so that ``tol`` means the same.

max(stationarity / s_d, infeasibility, complementarity / s_c) of the problem with f scaled
by s_f: s_d and s_c as in IPOPT; s_f = min(1, 100/‖∇f(w_start)‖∞) is IPOPT's gradient-based
objective scaling, and the objective bounds J_j ≤ δ_j are scaled alike by their gradients (s_b).

Every term but the objective bounds' is linear in s_f, so the model's evaluation (residual_outputs, in the
same compiled call) gives the unscaled maxima and sums over w, and the bounds held active at w (for the
convexification, solvers/sqp/convexify.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np


if TYPE_CHECKING:
    from solvers.sqp.model import Evaluation, SolveData

S_MAX = 100.0  # IPOPT's s_max in the scaling of the dual residual
ACTIVE_GAP = 1e-7  # a bound within this (relative to max(1, |bound|)) of w counts as active in the convexification


def residual_outputs(G: ca.SX, AtL: list[ca.SX], BtL: list[ca.SX], lam: ca.SX, lam_b: ca.SX, w: ca.SX, g: ca.SX,
                     cw: ca.SX, lbw: np.ndarray, ubw: np.ndarray) -> list[ca.SX]:
    """The scale-free parts of the KKT residual and the active-bound test at w, as expressions of the model's.

    G (n × n_obj) the objectives' gradients, AtL/BtL the stages' A_kᵀ λ_{k+1}, B_kᵀ λ_{k+1}, lam (nx × N+1),
    cw = c + Σ ν_j e_j.
    Outputs: (max|∇L|, max|g|, max λ⁺·gap_u, max λ⁻·gap_l, Σ|λ|, Σ|λ_b|, a NaN probe), the active mask (1.0
    where active), its centre (the step onto the bound). lbw, ubw enter as constants.
    """
    N, n = len(AtL), len(lbw)
    # ∇f + Σ ν_j ∇J_j + λ_b + the dynamics rows' Jcᵀλ (z_0 = x̂: +λ_0; z_{k+1} − F_k: +λ_{k+1}, −A_kᵀ λ_{k+1}, −B_kᵀ λ_{k+1}).
    parts = []
    for k in range(N):
        parts += [lam[:, k] - AtL[k], -BtL[k]]
    grad = ca.mtimes(G, cw) + lam_b + ca.vertcat(*parts, lam[:, N])
    fin_l, fin_u = np.isfinite(lbw), np.isfinite(ubw)
    lo, up = ca.fmax(-lam_b, 0), ca.fmax(lam_b, 0)
    comp_u = ca.vertcat(0, *[up[i] * (float(ubw[i]) - w[i]) for i in np.nonzero(fin_u)[0]])
    comp_l = ca.vertcat(0, *[lo[i] * (w[i] - float(lbw[i])) for i in np.nonzero(fin_l)[0]])
    sum_lam, sum_lam_b = ca.sum1(ca.fabs(ca.vec(lam))), ca.sum1(ca.fabs(lam_b))
    # fmax drops NaN: the plain sums carry it, so that a NaN anywhere gives a NaN residual as before.
    probe = ca.sum1(grad) + ca.sum1(g) + sum_lam + sum_lam_b
    scalars = ca.vertcat(ca.norm_inf(grad), ca.norm_inf(g), ca.mmax(comp_u), ca.mmax(comp_l), sum_lam, sum_lam_b,
                         probe)
    # The active-bound test: w within ACTIVE_GAP of a finite bound whose multiplier does not push it off
    # (equal bounds, a terminal set z_N = z̄, always); centre: the step to that bound.
    active, centre = [ca.SX(0)] * n, [ca.SX(0)] * n
    fixed = fin_l & (lbw == ubw)
    for i in np.nonzero(fin_l | fin_u)[0]:
        at_lb = at_ub = ca.SX(0)
        if fin_l[i]:
            sign_ok = 1 if fixed[i] else lam_b[i] <= 0
            at_lb = ca.logic_and(w[i] - float(lbw[i]) <= ACTIVE_GAP * max(1.0, abs(float(lbw[i]))), sign_ok)
        if fin_u[i]:
            sign_ok = 1 if fixed[i] else lam_b[i] >= 0
            near = float(ubw[i]) - w[i] <= ACTIVE_GAP * max(1.0, abs(float(ubw[i])))
            at_ub = ca.logic_and(ca.logic_and(near, sign_ok), ca.logic_not(at_lb))
        active[i] = ca.logic_or(at_lb, at_ub)
        centre[i] = ca.if_else(at_lb, float(lbw[i]) - w[i] if fin_l[i] else 0,
                               ca.if_else(at_ub, float(ubw[i]) - w[i] if fin_u[i] else 0, 0))
    return [scalars, ca.vertcat(*active), ca.vertcat(*centre)]


def multiplier_weights(c: np.ndarray, bounded: tuple, nu: np.ndarray) -> np.ndarray:
    """c + Σ_j ν_j e_j: the objectives' weights in the Lagrangian's gradient."""
    cw = c.copy()
    for j, v in zip(bounded, nu):
        cw[j] += v
    return cw


def objective_scaling(ev: Evaluation, c: np.ndarray, bounded: tuple) -> tuple[float, np.ndarray]:
    """(s_f, s_b) at the start: IPOPT's gradient-based scaling of f and of each bounded J_j."""
    s_f = min(1.0, S_MAX / max(float(abs(c @ ev.G).max()), 1e-300))
    if not bounded:
        return s_f, np.ones(0)
    s_b = np.minimum(1.0, S_MAX / np.maximum(abs(ev.G[list(bounded)]).max(axis=1, initial=0.0), 1e-300))
    return s_f, s_b


def kkt_residual(data: SolveData, ev: Evaluation, nu: np.ndarray, scale: tuple) -> float:
    """max(stationarity / s_d, infeasibility, complementarity / s_c) of the problem with f scaled by s_f, at the
    evaluated iterate (its multipliers those the evaluation was given: Model.evaluate)."""
    model, bounded, delta = data.model, data.bounded, data.delta
    s_f, s_b = scale
    gmax, gdef, comp_u, comp_l, sum_lam, sum_lam_b, probe = ev.kkt
    if not np.isfinite(probe):
        return float("nan")
    infeas, compl, sum_nu = gdef, s_f * max(comp_u, comp_l), 0.0
    for j, v, sb, dj in zip(bounded, nu, s_b, delta):
        excess = float(ev.J[j]) - dj
        infeas = max(infeas, sb * excess)
        compl = max(compl, abs(s_f * v * -excess))
        sum_nu += abs(s_f * v / sb)
    m = model.n_eq + len(bounded)
    s_d = max(S_MAX, (s_f * sum_lam + s_f * sum_lam_b + sum_nu) / (m + model.n)) / S_MAX
    s_c = max(S_MAX, s_f * sum_lam_b / model.n) / S_MAX
    return max(s_f * gmax / s_d, infeas, compl / s_c)
