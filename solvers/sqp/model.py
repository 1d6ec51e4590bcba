"""The SQP's CasADi model of one OCP and its evaluation, one compiled call per iteration.

Variables w = (z_0, u_0, …, z_N) as in the IPOPT backend. One call gives, per stage,
F_k, A_k = ∂F/∂z, B_k = ∂F/∂u, J_i,k, ∇J_i,k and (with the Hessian) the block of
Σ (c_i + ν_i) ∇²J_i − λᵀ∇²F (exact) or its Gauss-Newton part Σ σ_i 2 J_rᵀ W J_r, and for
each cone-bounded objective W^{1/2} r and W^{1/2} J_r (the Gauss-Newton model of J_j).
The model holds dimensions, bounds and compiled functions (the Riccati recursion of the
convexification among them, solvers/sqp/riccati.py), never the OCP itself: it is cached per OCP
(solvers.compiled.per_ocp).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from problems.ocp import OCP
from solvers.compiled import Compiled
from solvers.sqp.riccati import riccati_for


def _flat(M: ca.SX) -> ca.SX:
    """Row-major entries of M: a C-order numpy reshape gives M back."""
    return ca.vec(M.T)


@dataclass
class Evaluation:
    """One evaluation at w: values, derivatives, Hessian blocks."""

    J: np.ndarray  # (n_obj,)
    G: np.ndarray  # (n_obj, n) ∇J_i
    g: np.ndarray  # (N+1, nx) constraint values z_0 − x̂, z_{k+1} − F_k
    A: np.ndarray
    B: np.ndarray
    H: np.ndarray | None = None
    HN: np.ndarray | None = None
    cone_r: list | None = None
    cone_J: list | None = None
    cone_JN: list | None = None


def _stage_functions(ocp: OCP, cones: tuple[int, ...], exact: bool) -> tuple[ca.Function, ca.Function]:
    """(with Hessian, without): outputs F, A, B, J_i, ∇J_i, [H], [W^{1/2} r_j, W^{1/2} J_r,j] of one stage."""
    nx, nu, npar, no = ocp.nx, ocp.nu, ocp.np_stage, len(ocp.objectives)
    z, u, p, lam = ca.SX.sym("z", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar), ca.SX.sym("lam", nx)
    se, sg = ca.SX.sym("se", no), ca.SX.sym("sg", no)
    v = ca.vertcat(z, u)
    wts = [ca.SX.sym(f"W{i}", o.stage_weight.shape[1]) for i, o in enumerate(ocp.objectives)]
    Fz = ocp.dynamics(z, u)
    res = [o.stage_residual(z, u, p) for o in ocp.objectives]
    Js = [ca.dot(w * r, r) for w, r in zip(wts, res)]
    jac = [ca.jacobian(r, v) for r in res]
    grads = [ca.gradient(J, v).T for J in Js]
    first = [Fz, _flat(ca.jacobian(Fz, z)), _flat(ca.jacobian(Fz, u)), ca.vertcat(*Js), _flat(ca.vertcat(*grads))]
    H = sum(sg[i] * 2 * ca.mtimes(jac[i].T, ca.mtimes(ca.diag(wts[i]), jac[i])) for i in range(no))
    if exact:
        H = H + ca.hessian(sum(se[i] * Js[i] for i in range(no)) - ca.dot(lam, Fz), v)[0]
    full = first + [_flat(H)]
    for j in cones:
        sw = ca.sqrt(wts[j])
        full += [sw * res[j], _flat(ca.diag(sw) @ jac[j])]
    stage_in = [z, u, p, lam, se, sg, *wts]
    return ca.Function("stage", stage_in, [ca.vertcat(*full)]), ca.Function("stage1", stage_in, [ca.vertcat(*first)])


def _terminal_functions(ocp: OCP, cones: tuple[int, ...], exact: bool) -> tuple[ca.Function, ca.Function]:
    """(with Hessian, without): outputs J_i,N, ∇J_i,N, [H_N], [cone rows] of the terminal stage."""
    nx, npar, no = ocp.nx, ocp.np_stage, len(ocp.objectives)
    z, p = ca.SX.sym("z", nx), ca.SX.sym("p", npar)
    se, sg = ca.SX.sym("se", no), ca.SX.sym("sg", no)
    resN = [o.terminal_residual(z, p) for o in ocp.objectives]
    JN = [ca.dot(o.terminal_weight * r, r) for o, r in zip(ocp.objectives, resN)]
    jacN = [ca.jacobian(r, z) for r in resN]
    firstN = [ca.vertcat(*JN), _flat(ca.vertcat(*[ca.gradient(J, z).T for J in JN]))]
    HN = sum(sg[i] * 2 * ca.mtimes(jacN[i].T, ca.mtimes(ca.diag(ocp.objectives[i].terminal_weight), jacN[i]))
             for i in range(no))
    if exact:
        HN = HN + ca.hessian(sum(se[i] * JN[i] for i in range(no)), z)[0]
    fullN = firstN + [_flat(HN)]
    for j in cones:
        sw = np.sqrt(ocp.objectives[j].terminal_weight)
        fullN += [sw * resN[j], _flat(ca.diag(sw) @ jacN[j])]
    return (ca.Function("terminal", [z, p, se, sg], [ca.vertcat(*fullN)]),
            ca.Function("terminal1", [z, p, se, sg], [ca.vertcat(*firstN)]))


def _horizon(ocp: OCP, name: str, stage: ca.Function, term: ca.Function, jit: bool) -> Compiled:
    """(Z, U, P, Λ, σ_e, σ_g) → (stage outputs, one column per stage; terminal outputs), stages inlined."""
    N, nx, nu, npar, no = ocp.N, ocp.nx, ocp.nu, ocp.np_stage, len(ocp.objectives)
    Z, U = ca.SX.sym("Z", nx, N + 1), ca.SX.sym("U", nu, N)
    P, Lam = ca.SX.sym("P", npar, N + 1), ca.SX.sym("Lam", nx, N)
    se, sg = ca.SX.sym("se", no), ca.SX.sym("sg", no)
    cols = [stage(Z[:, k], U[:, k], P[:, k], Lam[:, k], se, sg, *[o.stage_weight[k] for o in ocp.objectives])
            for k in range(N)]
    return Compiled(name, [Z, U, P, Lam, se, sg], [ca.horzcat(*cols), term(Z[:, N], P[:, N], se, sg)], jit=jit)


def _values_function(ocp: OCP, jit: bool) -> Compiled:
    """(Z, U, P) → (J, F (nx × N)): what a trial point of the line search needs."""
    N, nx, nu, npar = ocp.N, ocp.nx, ocp.nu, ocp.np_stage
    Z, U, P = ca.SX.sym("Z", nx, N + 1), ca.SX.sym("U", nu, N), ca.SX.sym("P", npar, N + 1)
    J = ca.vertcat(*ocp.objective_expressions(Z, U, P))
    F = ca.horzcat(*[ocp.dynamics(Z[:, k], U[:, k]) for k in range(N)])
    return Compiled("sqp_values", [Z, U, P], [J, F], jit=jit)


def _rollout_function(ocp: OCP, jit: bool) -> Compiled:
    """(x̂, U) → Z (nx × N+1): the states the inputs give from x̂ under the model's dynamics."""
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    x0, U = ca.SX.sym("x0", nx), ca.SX.sym("U", nu, N)
    Z = [x0]
    for k in range(N):
        Z.append(ocp.dynamics(Z[-1], U[:, k]))
    return Compiled("sqp_rollout", [x0, U], [ca.horzcat(*Z)], jit=jit)


@dataclass(frozen=True)
class SolveData:
    """What one solve is about: the model, x̂, P (N+1, np), weights c, bounded objectives j and their δ_j."""

    model: "Model"
    x0: np.ndarray
    P: np.ndarray
    c: np.ndarray
    bounded: tuple[int, ...]
    delta: np.ndarray


class _Columns:
    """Consecutive column blocks of the stage outputs (N, width), reshaped per stage."""

    def __init__(self, S: np.ndarray) -> None:
        self.S, self.o = S, 0

    def take(self, width: int, shape: tuple) -> np.ndarray:
        block = self.S[:, self.o : self.o + width].reshape(self.S.shape[0], *shape)
        self.o += width
        return block


class Model:
    """CasADi functions of one (OCP, bounded objectives, Hessian kind), each one call per iteration."""

    def __init__(self, ocp: OCP, cones: tuple[int, ...], exact: bool, jit: bool = False) -> None:
        self.cones, self.exact = cones, exact
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        self.N, self.nx, self.nu, self.nv = N, nx, nu, nx + nu
        self.n = N * self.nv + nx
        self.no = len(ocp.objectives)
        self.iz = np.array([np.arange(k * self.nv, k * self.nv + nx) for k in range(N + 1)])
        self.iu = np.array([np.arange(k * self.nv + nx, (k + 1) * self.nv) for k in range(N)])
        self.lbw, self.ubw = self._bounds(ocp)
        stage_full, stage_first = _stage_functions(ocp, cones, exact)
        term_full, term_first = _terminal_functions(ocp, cones, exact)
        self._full = _horizon(ocp, "sqp_full", stage_full, term_full, jit)
        self._first = _horizon(ocp, "sqp_first", stage_first, term_first, jit)
        self._values = _values_function(ocp, jit)
        self._rollout = _rollout_function(ocp, jit)
        self.riccati = riccati_for(N, nx, nu, jit) if exact else None
        self.nr = [(ocp.objectives[j].stage_weight.shape[1], len(ocp.objectives[j].terminal_weight)) for j in cones]

    def _bounds(self, ocp: OCP) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of w: none on z_0 (fixed to x̂ instead), the state bounds on z_1 … z_N, the input bounds."""
        lbw, ubw = np.full(self.n, -np.inf), np.full(self.n, np.inf)
        lbx, ubx = ocp.state_bounds()
        lbw[self.iz[1:].ravel()], ubw[self.iz[1:].ravel()] = lbx, ubx
        lbw[self.iu.ravel()], ubw[self.iu.ravel()] = np.tile(ocp.lbu, ocp.N), np.tile(ocp.ubu, ocp.N)
        lbw.flags.writeable = ubw.flags.writeable = False  # shared by every solve of this OCP
        return lbw, ubw

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return w[self.iz], w[self.iu]

    def values(self, w: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J, F) with F (N, nx)."""
        Z, U = self.split(w)
        J, F = self._values(Z.T, U.T, P.T)
        return J.ravel(), np.ascontiguousarray(F.T)

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States (N+1, nx) that the inputs U (N, nu) give from x̂."""
        return np.ascontiguousarray(self._rollout(x0, U.T)[0].T)

    def evaluate(self, w: np.ndarray, x0: np.ndarray, P: np.ndarray, lam: np.ndarray, se: np.ndarray,
                 sg: np.ndarray, hessian: bool = True) -> Evaluation:
        N, nx, nu, nv, no = self.N, self.nx, self.nu, self.nv, self.no
        Z, U = self.split(w)
        S, T = (self._full if hessian else self._first)(Z.T, U.T, P.T, lam[1:].T, se, sg)
        # Rows per stage in C order: numpy's sums (J = Σ_k J_k) round by memory layout.
        cols, T = _Columns(np.ascontiguousarray(S.T)), T.ravel()
        F, A, B = cols.take(nx, (nx,)), cols.take(nx * nx, (nx, nx)), cols.take(nx * nu, (nx, nu))
        Jk, Gk = cols.take(no, (no,)), cols.take(no * nv, (no, nv))
        J = Jk.sum(axis=0) + T[:no]
        G = np.concatenate([Gk.transpose(1, 0, 2).reshape(no, N * nv), T[no : no + no * nx].reshape(no, nx)], axis=1)
        g = np.vstack([Z[:1] - x0, Z[1:] - F])
        ev = Evaluation(J, G, g, A, B)
        if hessian:
            self._hessian_blocks(ev, cols, T[no + no * nx :])
        return ev

    def _hessian_blocks(self, ev: Evaluation, cols: _Columns, T: np.ndarray) -> None:
        """H, H_N and the cone rows, read after the first-order outputs (T: the terminal ones left)."""
        nx, nv = self.nx, self.nv
        ev.H = cols.take(nv * nv, (nv, nv))
        ev.HN = T[: nx * nx].reshape(nx, nx)
        t = nx * nx
        ev.cone_r, ev.cone_J, ev.cone_JN = [], [], []
        for nr, nrN in self.nr:
            r = cols.take(nr, (nr,))
            ev.cone_J.append(cols.take(nr * nv, (nr, nv)))
            rN, JN = T[t : t + nrN], T[t + nrN : t + nrN + nrN * nx].reshape(nrN, nx)
            t += nrN + nrN * nx
            ev.cone_r.append(np.concatenate([r.ravel(), rN]))
            ev.cone_JN.append(JN)
