"""Termination of the SQP: the KKT residual, scaled like IPOPT's, so that ``tol`` means the same.

max(stationarity / s_d, infeasibility, complementarity / s_c) of the problem with f scaled
by s_f: s_d and s_c as in IPOPT; s_f = min(1, 100/‖∇f(w_start)‖∞) is IPOPT's gradient-based
objective scaling, and the objective bounds J_j ≤ δ_j are scaled alike by their gradients (s_b).
"""

from __future__ import annotations

import numpy as np

from solvers.sqp.model import Evaluation, SolveData

S_MAX = 100.0  # IPOPT's s_max in the scaling of the dual residual


def objective_scaling(ev: Evaluation, c: np.ndarray, bounded: tuple) -> tuple[float, np.ndarray]:
    """(s_f, s_b) at the start: IPOPT's gradient-based scaling of f and of each bounded J_j."""
    s_f = min(1.0, S_MAX / max(float(np.max(np.abs(c @ ev.G))), 1e-300))
    s_b = np.minimum(1.0, S_MAX / np.maximum(np.max(np.abs(ev.G[list(bounded)]), axis=1, initial=0.0), 1e-300))
    return s_f, s_b


def kkt_residual(data: SolveData, ev: Evaluation, w: np.ndarray, lam: np.ndarray, lam_b: np.ndarray, nu: np.ndarray,
                 scale: tuple) -> float:
    """max(stationarity / s_d, infeasibility, complementarity / s_c) of the problem with f scaled by s_f."""
    model, c, bounded, delta = data.model, data.c, data.bounded, data.delta
    lbw, ubw = model.lbw, model.ubw
    s_f, s_b = scale
    c, lam, lam_b, nu = s_f * c, s_f * lam, s_f * lam_b, s_f * nu / s_b
    grad = c @ ev.G + ((nu * s_b) @ ev.G[list(bounded)] if len(bounded) else 0.0) + lam_b
    grad[model.iz] += lam
    grad[model.iz[:-1]] -= np.einsum("kij,ki->kj", ev.A, lam[1:])
    grad[model.iu] -= np.einsum("kij,ki->kj", ev.B, lam[1:])
    Jb = ev.J[list(bounded)] if len(bounded) else np.zeros(0)
    infeas = max(float(np.max(np.abs(ev.g))), float(np.max(s_b * (Jb - delta), initial=0.0)))
    up, lo = np.maximum(lam_b, 0.0), np.maximum(-lam_b, 0.0)
    gap_u = np.where(np.isfinite(ubw), ubw - w, 0.0)
    gap_l = np.where(np.isfinite(lbw), w - lbw, 0.0)
    # A multiplier at an infinite bound is a stationarity error already; complementarity needs finite gaps.
    compl = max(float(np.max(up * gap_u, initial=0.0)), float(np.max(lo * gap_l, initial=0.0)),
                float(np.max(np.abs(nu * s_b * (delta - Jb)), initial=0.0)))
    m = lam.size + len(bounded)
    s_d = max(S_MAX, (np.abs(lam).sum() + np.abs(lam_b).sum() + np.abs(nu).sum()) / (m + model.n)) / S_MAX
    s_c = max(S_MAX, np.abs(lam_b).sum() / model.n) / S_MAX
    return max(float(np.max(np.abs(grad))) / s_d, infeas, compl / s_c)
