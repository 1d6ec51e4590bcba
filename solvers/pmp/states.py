"""The state bounds of the PMP backends: log-barriers on inequalities, an augmented Lagrangian on equalities.

The PMP shoots in U (the states come from the forward sweep (17a)), so a bound on z_k (k = 1 … N;
z_0 = x̂ is data) is a term of the barrier objective Φ at stage k, ℓ_k for k < N and E for z_N:

    inequality lb < ub (a finite side):  −γ Σ_j log(z_k(j) − lb(j)) − γ Σ_j log(ub(j) − z_k(j)),
    equality   lb = ub = z̄ (the terminal set ξ̃_N = 0 of (27)): μ_kᵀ g_k + (ρ/2) ‖g_k‖²,  g_k = z_k − z̄,

which a log-barrier cannot express. The costates (17c) take their gradients at z_k, the
Riccati blocks (solvers.pmp.riccati) their curvature on H_zz,k's (E_zz's) diagonal: the
barrier's γ/gap² and ρ on the equalities (g is linear in z_k, so that is exact). μ, ρ are
the method of multipliers' (solvers.pmp.augmented): μ ← μ + ρ g after each inner solve.

δ ≥ 0 relaxes the barrier (Hauser and Saccon's relaxed log-barrier): below a gap δ w (w = ub − lb
where both are finite, else 1) log x is continued by its second-order Taylor polynomial at δ w,
log(δw) + (x − δw)/(δw) − (x − δw)²/(2(δw)²), which is C², finite for every x, and equal to log x
at every gap ≥ δ w. The PMP cannot move a state inside its bounds by a fraction-to-boundary rule
(it is a nonlinear function of U), so a start whose rollout is not strictly inside (the nominal cold
start U = 0 keeps ṡ = 0 on its bound ṡ ≥ 0) is solved relaxed, δ = RELAX, and the relaxation is
dropped at the first accepted iterate where it is inactive (every gap ≥ δ w: there the relaxed and
the exact Φ coincide), or, at a relaxed solution, if that is strictly inside; one that is not gets
δ/10 (solvers.pmp.newton). Relaxed rather than shifted bounds (log(x + σ w)): a shifted wall cannot
be moved past an iterate that presses against it, and where the solution has the bound active
(authors-lo-section5's ṡ ≥ 0) the iterates of the shifted problem stayed outside and the shift stalled.
With δ = 0 the terms are the exact log-barrier, infinite outside: the line search rejects a trial
whose rollout leaves the interior.

Multipliers in the IPOPT backend's convention (result.lam_z, rows z_0 … z_N, z_0's 0): the barrier's
γ/(ub − z) − γ/(z − lb) on inequalities (> 0 at the upper bound), μ + ρ g on equalities
(L = f + μᵀ(z − z̄)).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from problems.ocp import OCP
from solvers.pmp.bounds import PUSH

RELAX = PUSH  # the relaxation δ (in widths) of a start outside the state bounds


class StateBounds:
    """lbx ≤ z_k ≤ ubx (k = 1 … N−1) and the terminal set lbx_N ≤ z_N ≤ ubx_N, rows k − 1 of (N, nx) arrays."""

    def __init__(self, ocp: OCP) -> None:
        lb, ub = (np.asarray(b, float).reshape(ocp.N, ocp.nx) for b in ocp.state_bounds())
        self.lb, self.ub = lb, ub
        self.eq = np.isfinite(lb) & (lb == ub)  # equalities: the augmented Lagrangian
        self.has_lb = np.isfinite(lb) & ~self.eq
        self.has_ub = np.isfinite(ub) & ~self.eq
        self.width = np.where(self.has_lb & self.has_ub, ub - lb, 1.0)
        self.any = bool(np.any(self.eq | self.has_lb | self.has_ub))
        self.equalities = bool(np.any(self.eq))

    def row_key(self, k: int) -> bytes | None:
        """What identifies z_k's bounds (k = 1 … N), or None where it has none: equal rows share their terms."""
        r = k - 1
        if not np.any(self.eq[r] | self.has_lb[r] | self.has_ub[r]):
            return None
        return self.lb[r].tobytes() + self.ub[r].tobytes()

    # -- symbolic: the stage terms of Φ --------------------------------------------------
    def term(self, z: ca.SX, k: int, gamma: ca.SX, relax: ca.SX, mu: ca.SX, rho: ca.SX) -> ca.SX:
        """The barrier (relaxed below a gap δ w) and AL terms of z_k (k = 1 … N) in Φ; 0 where z_k has no bounds."""
        r = k - 1
        out = ca.SX(0)
        for j in range(z.numel()):
            d = relax * self.width[r, j]
            if self.has_lb[r, j]:
                out -= gamma * _relaxed_log(z[j] - self.lb[r, j], d)
            if self.has_ub[r, j]:
                out -= gamma * _relaxed_log(self.ub[r, j] - z[j], d)
            if self.eq[r, j]:
                g = z[j] - self.lb[r, j]
                out += g * (mu[j] + 0.5 * rho * g)
        return out

    # -- numeric, Z (nx, N+1) --------------------------------------------------------------
    def _gaps(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(z − lb, ub − z) of z_1 … z_N as (N, nx), +∞ where that side is not a barrier."""
        X = Z[:, 1:].T
        with np.errstate(invalid="ignore"):
            return np.where(self.has_lb, X - self.lb, np.inf), np.where(self.has_ub, self.ub - X, np.inf)

    def inside(self, Z: np.ndarray, relax: float = 0.0) -> bool:
        """Strictly inside the inequality bounds; with relax = δ > 0, every gap ≥ δ w (the relaxation inactive)."""
        if not self.any:
            return True
        lo, hi = self._gaps(Z)
        if relax > 0:
            return bool(np.all(lo >= relax * self.width) and np.all(hi >= relax * self.width))
        return bool(np.all(lo > 0) and np.all(hi > 0))

    def curvature(self, Z: np.ndarray, gamma: float, relax: float, rho: float) -> np.ndarray:
        """(nx, N+1): the terms' Hessian diagonal at z_0 … z_N, γ/max(gap, δw)² per barrier side, ρ per equality."""
        lo, hi = self._gaps(Z)
        d = relax * self.width
        with np.errstate(divide="ignore"):
            C = gamma / np.maximum(lo, d) ** 2 + gamma / np.maximum(hi, d) ** 2 + rho * self.eq
        return np.concatenate([np.zeros((Z.shape[0], 1)), C.T], axis=1)

    def residual(self, Z: np.ndarray) -> np.ndarray:
        """g = z − z̄ on the equalities (N, nx), 0 elsewhere."""
        return np.where(self.eq, Z[:, 1:].T - np.where(self.eq, self.lb, 0.0), 0.0)

    def violation(self, Z: np.ndarray) -> float:
        """‖g‖∞ / max(1, |z̄|) over the equalities (0 without any)."""
        if not self.equalities:
            return 0.0
        return float(np.max(np.abs(self.residual(Z)) / np.maximum(1.0, np.abs(np.where(self.eq, self.lb, 0.0)))))

    def multipliers(self, Z: np.ndarray, gamma: float, mu: np.ndarray) -> np.ndarray:
        """lam_z (N+1, nx) in IPOPT's sign: γ/(ub − z) − γ/(z − lb) on inequalities, μ (nx, N) on equalities."""
        if not self.any:  # every gap +∞: γ/∞ − γ/∞ = 0 (γ > 0, an option), on every step of such a closed loop
            return np.zeros((Z.shape[1], Z.shape[0]))
        lo, hi = self._gaps(Z)
        with np.errstate(divide="ignore"):
            lam = gamma / hi - gamma / lo + np.where(self.eq, mu.T, 0.0)
        return np.vstack([np.zeros((1, Z.shape[0])), lam])

    def initial_multipliers(self, lam_z: np.ndarray | None, nx: int) -> np.ndarray:
        """μ (nx, N) from a guess's lam_z (N+1, nx) on the equalities (the previous solve's, shifted), else 0."""
        N = self.eq.shape[0]
        if lam_z is None or np.shape(lam_z) != (N + 1, nx) or not np.all(np.isfinite(lam_z)):
            return np.zeros((nx, N))
        return np.where(self.eq, np.asarray(lam_z, float)[1:], 0.0).T


def _relaxed_log(x: ca.SX, d: ca.SX) -> ca.SX:
    """log x for x ≥ d, its second-order Taylor polynomial at d below (d = 0: log x, −∞ at x ≤ 0)."""
    return ca.if_else(x >= d, ca.log(ca.fmax(x, d)), ca.log(d) + (x - d) / d - (x - d) ** 2 / (2 * d**2))


def state_terms(states: StateBounds) -> list:
    """Per k = 1 … N the function (z, γ, δ, μ_k, ρ_x) → (term, gradient) of z_k's bounds in Φ, or None without any.

    One function per distinct row of bounds (the stages before N share theirs): inlined in the sweeps.
    """
    N, nx = states.eq.shape
    z, gamma, relax, mu, rho = (ca.SX.sym("z", nx), ca.SX.sym("gamma"), ca.SX.sym("relax"), ca.SX.sym("mu", nx),
                                ca.SX.sym("rho"))
    made, out = {}, [None]
    for k in range(1, N + 1):
        row = states.row_key(k)
        if row is not None and row not in made:
            t = states.term(z, k, gamma, relax, mu, rho)
            made[row] = ca.Function("pmp_state_terms", [z, gamma, relax, mu, rho], [t, ca.gradient(t, z)])
        out.append(made.get(row))
    return out
