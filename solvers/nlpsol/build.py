"""The multiple-shooting NLP that the CasADi nlpsol backends (IPOPT, FATROP, sqpmethod) share.

The variables are ordered stage by stage (docs/formats.md, "Stage-wise form"),

    w = (z_0, u_0, z_1, u_1, …, z_{N−1}, u_{N−1}, z_N),                          (1)

the parameters are p = (vec(P), c): the stage parameters p_0 … p_N and the weights c, and

    minimise    f(w, p) = Σ_i c_i J_i(Z, U, P)                                    (2)
    subject to  z_{k+1} − F(z_k, u_k) = 0                k = 0 … N−1 (the gaps)   (3)
                J_j(Z, U, P) ≤ δ_j                       j bounded                (4)
                z_0 = x̂,  lbu ≤ u_k ≤ ubu,  lbx ≤ z_k ≤ ubx,  lbx_N ≤ z_N ≤ ubx_N  (5)
                g_N(z_N, p_N) ≤ 0                        where the OCP has one    (5')

(5) are bounds on w (z_0 = x̂ a fixed variable, written into the bounds at every solve);
g = (3, 4, 5'), in this order. δ_j is the upper bound of its row of g.

**Running sums.** (4) couples every stage, which a structure-exploiting solver (FATROP, HPIPM)
cannot take. It is written exactly with one state c_j per bounded objective that accumulates
J_j's stage terms ℓ_j,k = r_j,kᵀ diag(W_j,k) r_j,k (problems/ocp.py):

    c_j,0 = 0,   c_j,k+1 = c_j,k + ℓ_j(z_k, u_k, p_k),   c_j,N + ℓ_j,N(z_N, p_N) ≤ δ_j    (6)

The NLP state becomes z̃_k = (z_k, c_k): the gaps (3) gain the rows of (6), and (4) becomes one
constraint of stage N. Its multiplier is still ν_j of L = f + ν_j (J_j − δ_j); the gap rows of
c_j carry −ν_j at every stage, and the multipliers of the z rows are those of (3) unchanged.
(6) is scaled by σ_j = 1/max(1, |δ_j|), a parameter, so that its rows are of order one.

**Objective scaling** (FATROP and sqpmethod, which scale nothing themselves): IPOPT's
gradient-based rule, f scaled by s_f = min(1, 100/‖∇f(w⁰)‖∞) at the starting point w⁰, applied
to the weights c; every multiplier of the scaled NLP is s_f times the problem's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from problems.ocp import OCP, Guess, Scalarization
from solvers.compiled import Compiled

MAX_GRADIENT = 100.0  # IPOPT's nlp_scaling_max_gradient


@dataclass(frozen=True)
class Layout:
    """Where z_k, c_k and u_k sit in w (1): stage k holds (z_k, c_k, u_k), stage N holds (z_N, c_N)."""

    N: int
    nx: int
    nu: int
    n_sums: int = 0  # running sums c_k (6), appended to each state

    @property
    def nz(self) -> int:
        """The NLP's state per stage: z̃ = (z, c)."""
        return self.nx + self.n_sums

    def pack(self, Z: np.ndarray, U: np.ndarray, C: np.ndarray | None = None) -> np.ndarray:
        """w of (1) from Z (N+1, nx), U (N, nu) and the running sums C (N+1, n_sums)."""
        states = Z if C is None else np.hstack([Z, C])
        parts = []
        for k in range(self.N):
            parts += [states[k], U[k]]
        parts.append(states[self.N])
        return np.concatenate(parts)

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Z, U, C) of w: copies, (N+1, nx), (N, nu), (N+1, n_sums)."""
        stride = self.nz + self.nu
        stages = w[: self.N * stride].reshape(self.N, stride)
        states = np.vstack([stages[:, : self.nz], w[self.N * stride :]])
        return states[:, : self.nx].copy(), stages[:, self.nz :].copy(), states[:, self.nx :].copy()


def stage_terms(ocp: OCP, j: int, Z: ca.SX, U: ca.SX, P: ca.SX) -> tuple[list[ca.SX], ca.SX]:
    """J_j's stage terms ℓ_j,0 … ℓ_j,N−1 and terminal term ℓ_j,N: J_j = Σ_k ℓ_j,k + ℓ_j,N."""
    obj = ocp.objectives[j]
    terms = []
    for k in range(ocp.N):
        r = obj.stage_residual(Z[:, k], U[:, k], P[:, k])
        terms.append(ca.dot(obj.stage_weight[k] * r, r))
    r = obj.terminal_residual(Z[:, ocp.N], P[:, ocp.N])
    return terms, ca.dot(obj.terminal_weight * r, r)


@dataclass(frozen=True)
class NLP:
    """One multiple-shooting NLP: the nlpsol problem, its bounds and how to read and write it.

    Holds no reference to the OCP (it is cached per OCP by solvers.compiled.per_ocp).
    """

    problem: dict  # {"x", "p", "f", "g"} for ca.nlpsol
    layout: Layout
    lbw: np.ndarray  # bounds (5) on w; the z_0 block is overwritten with x̂ at every solve
    ubw: np.ndarray
    n_bounds: int  # rows (4) after the gaps
    n_terminal: int  # rows (5') after those
    running: Compiled | None  # (Z, U, P) -> C: the running sums (6) of a guess
    weights: slice  # where c sits in p
    objective_gradient: Compiled | None = None  # (w, p) -> ∇f, for the objective scaling

    def structure(self) -> dict:
        """Stage sizes for FATROP and HPIPM: N, nx, nu and ng (non-gap rows) per stage 0 … N."""
        L = self.layout
        return {"N": L.N, "nx": [L.nz] * (L.N + 1), "nu": [L.nu] * L.N + [0],
                "ng": [0] * L.N + [self.n_bounds + self.n_terminal]}

    def scaling(self, scal: Scalarization) -> np.ndarray:
        """σ_j of the running sums (6), 1/max(1, |δ_j|); ones without them."""
        deltas = np.array([d for _, d in scal.bounds], dtype=float)
        return np.ones(len(deltas)) if self.running is None else 1.0 / np.maximum(1.0, np.abs(deltas))

    def arguments(self, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess, warm: bool) -> dict:
        """The solver call's inputs: start (primal, and with ``warm`` the multipliers), p and bounds."""
        L = self.layout
        lbw, ubw = self.lbw.copy(), self.ubw.copy()
        lbw[: L.nx] = ubw[: L.nx] = x0
        Z0 = np.array(guess.Z, dtype=float)
        Z0[0] = x0
        zeros = np.zeros(L.N * L.nz)
        deltas = [d for _, d in scal.bounds]
        p = [P.ravel(), np.asarray(scal.weights, float)]
        C0 = None
        if self.running is not None:
            sigma = self.scaling(scal)
            C0 = sigma * self.running(Z0.T, guess.U.T, P.T)[0].T
            p.append(sigma)
            deltas = sigma * np.asarray(deltas)
        rows = self.n_bounds + self.n_terminal
        args = {
            "x0": L.pack(Z0, guess.U, C0), "p": np.concatenate(p), "lbx": lbw, "ubx": ubw,
            "lbg": np.concatenate([zeros, np.full(rows, -np.inf)]),
            "ubg": np.concatenate([zeros, deltas, np.zeros(self.n_terminal)]),
        }
        if warm:
            args.update(self._multipliers(guess, scal))
        return args

    def _multipliers(self, guess: Guess, scal: Scalarization) -> dict:
        """lam_x0, lam_g0 from a previous solution; the rows of (6) carry ν/σ, the sums' gaps −ν/σ.

        (5') starts from zero multipliers: a Guess does not carry them.
        """
        L = self.layout
        lam_z = np.array(guess.lam_z, dtype=float)
        lam_z[0] = guess.lam_dyn[0]
        nu = guess.nu if guess.nu is not None and len(guess.nu) == self.n_bounds else np.zeros(self.n_bounds)
        gaps, terminal = guess.lam_dyn[1:], np.zeros(self.n_terminal)
        if L.n_sums:
            nu = np.asarray(nu, float) / self.scaling(scal)
            sums = np.tile(-nu, (L.N + 1, 1))
            return {"lam_x0": L.pack(lam_z, guess.lam_u, sums),
                    "lam_g0": np.concatenate([np.hstack([gaps, sums[1:]]).ravel(), nu, terminal])}
        return {"lam_x0": L.pack(lam_z, guess.lam_u), "lam_g0": np.concatenate([gaps.ravel(), nu, terminal])}

    def scale_objective(self, args: dict) -> float:
        """Scale f in ``args`` by s_f = min(1, 100/‖∇f(w⁰)‖∞) (the weights and any initial multipliers)."""
        gradient = np.max(np.abs(self.objective_gradient(args["x0"], args["p"])[0]), initial=0.0)
        s_f = min(1.0, MAX_GRADIENT / gradient) if np.isfinite(gradient) and gradient > 0 else 1.0
        args["p"] = args["p"].copy()
        args["p"][self.weights] *= s_f
        for key in ("lam_x0", "lam_g0"):
            if key in args:
                args[key] = s_f * args[key]
        return s_f

    def solution(self, sol: dict, scal: Scalarization, s_f: float = 1.0) -> tuple[np.ndarray, ...]:
        """(w, Z, U, lam_dyn, lam_u, lam_z, ν) in the SolveResult conventions (solvers/result.py).

        s_f: the objective scaling the solve ran with (its multipliers are divided by it).
        """
        L = self.layout
        w = np.asarray(sol["x"]).ravel()
        Z, U, _ = L.unpack(w)
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        if s_f != 1.0:
            lam_x, lam_g = lam_x / s_f, lam_g / s_f
        lam_z, lam_u, _ = L.unpack(lam_x)
        gaps = lam_g[: L.N * L.nz].reshape(L.N, L.nz)[:, : L.nx]
        lam_dyn = np.vstack([lam_z[:1], gaps])  # z_0's bound multiplier is the initial condition's
        lam_z[0] = 0.0
        nu = lam_g[L.N * L.nz : L.N * L.nz + self.n_bounds].copy()
        if self.running is not None:
            nu *= self.scaling(scal)
        return w, Z, U, lam_dyn, lam_u, lam_z, nu


def multiple_shooting(ocp: OCP, bounded: tuple[int, ...], running_sums: bool = False,
                      objective_scaling: bool = False) -> NLP:
    """The NLP (1)-(5') for the bounded objectives ``bounded``; with ``running_sums`` (4) as (6).

    ``objective_scaling``: with the gradient that NLP.scale_objective needs.
    """
    nlp = _multiple_shooting(ocp, bounded, running_sums)
    if not objective_scaling:
        return nlp
    x, p, f = (nlp.problem[k] for k in ("x", "p", "f"))
    return replace(nlp, objective_gradient=Compiled("objective_gradient", [x, p], [ca.gradient(f, x)]))


def _multiple_shooting(ocp: OCP, bounded: tuple[int, ...], running_sums: bool) -> NLP:
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    Z = ca.SX.sym("Z", nx, N + 1)
    U = ca.SX.sym("U", nu, N)
    P = ca.SX.sym("P", ocp.np_stage, N + 1)
    c = ca.SX.sym("c", len(ocp.objectives))
    J = ocp.objective_expressions(Z, U, P)
    f = sum(c[i] * J[i] for i in range(len(J)))
    p = ca.vertcat(ca.vec(P), c)
    if running_sums and bounded:
        return _with_running_sums(ocp, bounded, Z, U, P, f, p)
    g = [Z[:, k + 1] - ocp.dynamics(Z[:, k], U[:, k]) for k in range(N)]
    g += [J[j] for j in bounded]  # J_j ≤ δ_j, δ_j as the row's upper bound
    g += _terminal_inequality(ocp, Z, P)
    w = ca.vertcat(*[ca.vertcat(Z[:, k], U[:, k]) for k in range(N)], Z[:, N])
    layout = Layout(N, nx, nu)
    lbw, ubw = _bounds(ocp, layout)
    return NLP({"x": w, "p": p, "f": f, "g": ca.vertcat(*g)}, layout, lbw, ubw, len(bounded),
               ocp.n_terminal_inequality, None, _weights(ocp))


def _with_running_sums(ocp: OCP, bounded: tuple[int, ...], Z: ca.SX, U: ca.SX, P: ca.SX, f: ca.SX,
                       p: ca.SX) -> NLP:
    """(1)-(5) with the bounds (4) as the running sums (6), scaled by σ_j: every row of g couples one stage."""
    N = ocp.N
    C = ca.SX.sym("C", len(bounded), N + 1)
    sigma = ca.SX.sym("sigma", len(bounded))  # 1/max(1, |δ_j|): the sums and their bound of order one
    terms = [stage_terms(ocp, j, Z, U, P) for j in bounded]
    g = []
    for k in range(N):
        g.append(Z[:, k + 1] - ocp.dynamics(Z[:, k], U[:, k]))
        g.append(C[:, k + 1] - C[:, k] - sigma * ca.vertcat(*[stages[k] for stages, _ in terms]))
    g.append(C[:, N] + sigma * ca.vertcat(*[terminal for _, terminal in terms]))  # σ (c_N + ℓ_N) ≤ σ δ
    g += _terminal_inequality(ocp, Z, P)
    states = ca.vertcat(Z, C)
    w = ca.vertcat(*[ca.vertcat(states[:, k], U[:, k]) for k in range(N)], states[:, N])
    layout = Layout(N, ocp.nx, ocp.nu, len(bounded))
    lbw, ubw = _bounds(ocp, layout)
    running = Compiled("running_sums", [Z, U, P], [ca.vertcat(*[_cumulative(stages) for stages, _ in terms])])
    problem = {"x": w, "p": ca.vertcat(p, sigma), "f": f, "g": ca.vertcat(*g)}
    return NLP(problem, layout, lbw, ubw, len(bounded), ocp.n_terminal_inequality, running, _weights(ocp))


def _weights(ocp: OCP) -> slice:
    """c's place in p = (vec(P), c, …)."""
    start = ocp.np_stage * (ocp.N + 1)
    return slice(start, start + len(ocp.objectives))


def _terminal_inequality(ocp: OCP, Z: ca.SX, P: ca.SX) -> list[ca.SX]:
    """(5'): the rows g_N(z_N, p_N), upper bound 0; none where the OCP has no terminal inequality."""
    if ocp.terminal_inequality is None:
        return []
    return [ocp.terminal_inequality(Z[:, ocp.N], P[:, ocp.N])]


def _cumulative(terms: list[ca.SX]) -> ca.SX:
    """(c_0, …, c_N) of (6) as a row: c_0 = 0, c_k+1 = c_k + ℓ_k."""
    sums = [ca.SX(0)]
    for term in terms:
        sums.append(sums[-1] + term)
    return ca.horzcat(*sums)


def _bounds(ocp: OCP, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """(5) on w; the running sums start at 0 and are free after."""
    fixed, free = np.zeros(layout.n_sums), np.full(layout.n_sums, np.inf)
    lb, ub = [], []
    for k in range(ocp.N):
        lb += [ocp.lbx, fixed if k == 0 else -free, ocp.lbu]
        ub += [ocp.ubx, fixed if k == 0 else free, ocp.ubu]
    lbN, ubN = ocp.terminal_bounds
    lb += [lbN, -free]
    ub += [ubN, free]
    return np.concatenate(lb), np.concatenate(ub)


class OptimalityError:
    """IPOPT's overall NLP error (its eq. (5)) at a returned primal-dual point of the NLP as solved.

        E = max(‖∇f + ∇gᵀλ_g + λ_x‖∞ / s_d,  constraint violation,  complementarity / s_d),
        s_d = max(100, (‖λ_g‖₁ + ‖λ_x‖₁)/(n + m)) / 100,

    with CasADi's multipliers (λ > 0 at an upper bound); the complementarity of a row or
    variable is |λ|·(its distance to the bound λ acts on).
    """

    def __init__(self, nlp: NLP) -> None:
        w, p, f, g = (nlp.problem[k] for k in ("x", "p", "f", "g"))
        lam_g = ca.SX.sym("lam_g", g.numel())
        self.gradient = Compiled("lagrangian_gradient", [w, p, lam_g], [ca.gradient(f + ca.dot(lam_g, g), w)])

    def __call__(self, sol: dict, args: dict) -> float:
        w, g = np.asarray(sol["x"]).ravel(), np.asarray(sol["g"]).ravel()
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        dual = self.gradient.flat(w, args["p"], lam_g)[0] + lam_x
        s_d = max(100.0, (np.abs(lam_g).sum() + np.abs(lam_x).sum()) / max(1, len(w) + len(g))) / 100.0
        violation, compl = 0.0, 0.0
        for v, lam, lb, ub in ((w, lam_x, args["lbx"], args["ubx"]), (g, lam_g, args["lbg"], args["ubg"])):
            lb, ub = np.broadcast_to(lb, v.shape), np.broadcast_to(ub, v.shape)
            violation = max(violation, float(np.max(np.maximum(v - ub, lb - v), initial=0.0)))
            gap = np.where(lam > 0, ub - v, v - lb)
            finite = np.isfinite(gap)  # a multiplier on an infinite bound counts in full
            products = np.where(finite, lam * np.where(finite, gap, 0.0), lam)
            compl = max(compl, float(np.max(np.abs(products), initial=0.0)))
        return max(float(np.max(np.abs(dual), initial=0.0)) / s_d, violation, compl / s_d)
