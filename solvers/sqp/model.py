"""The SQP's CasADi model of one OCP and its evaluation, one compiled call per iteration.

Variables w = (z_0, u_0, …, z_N) as in the IPOPT backend. One call gives the defects g, per stage
A_k = ∂F/∂z, B_k = ∂F/∂u, and J_i, ∇J_i, the blocks of
Σ (c_i + ν_i) ∇²J_i − λᵀ∇²F (exact) or its Gauss-Newton part Σ σ_i 2 J_rᵀ W J_r, for
each cone-bounded objective W^{1/2} r and W^{1/2} J_r (the Gauss-Newton model of J_j), and the
KKT residual's terms and the bounds active at w (solvers/sqp/kkt.py). A second call gives what a
trial point of the line search needs (and RTI's new iterate). The model holds dimensions, bounds, the Jacobians' sparsity
and compiled functions (the Riccati recursion of the convexification among them,
solvers/sqp/riccati.py), never the OCP itself: it is cached per OCP (solvers.compiled.per_ocp).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from problems.ocp import OCP
from solvers.compiled import Compiled, compiled_or_inlined
from solvers.sqp.kkt import residual_outputs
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
    # The KKT residual's parts at (w, λ, λ_b) (kkt.residual_outputs), the bounds held active at w, the steps onto them.
    kkt: np.ndarray | None = None
    active: np.ndarray | None = None
    centre: np.ndarray | None = None
    finite: bool = True  # J, ∇J and the stage Hessian blocks all finite (the evaluation's probe)
    hdiag: float = 1.0  # max(1, |diagonal entries of H_k and H_N|), the scale of the active bounds' curvature
    H: np.ndarray | None = None
    HN: np.ndarray | None = None
    cone_r: list | None = None
    cone_J: list | None = None
    cone_JN: list | None = None


def _stage_function(ocp: OCP, cones: tuple[int, ...], exact: bool) -> ca.Function:
    """Outputs F, A, B, J_i, ∇J_i, H, [W^{1/2} r_j, W^{1/2} J_r,j] of one stage, one each, then Aᵀλ and Bᵀλ (the
    dynamics rows' part of ∇L), the stage's finiteness probe Σ x·0 over J_i, ∇J_i and H (0 where all are finite,
    NaN otherwise: ``zero`` is an input, so that the product is not simplified away; a sum of the entries themselves
    could overflow) and max |diag H|."""
    nx, nu, npar, no = ocp.nx, ocp.nu, ocp.np_stage, len(ocp.objectives)
    z, u, p, lam = ca.SX.sym("z", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar), ca.SX.sym("lam", nx)
    se, sg, zero = ca.SX.sym("se", no), ca.SX.sym("sg", no), ca.SX.sym("zero")
    v = ca.vertcat(z, u)
    wts = [ca.SX.sym(f"W{i}", o.stage_weight.shape[1]) for i, o in enumerate(ocp.objectives)]
    Fz = ocp.dynamics(z, u)
    res = [o.stage_residual(z, u, p) for o in ocp.objectives]
    Js = [ca.dot(w * r, r) for w, r in zip(wts, res)]
    jac = [ca.jacobian(r, v) for r in res]
    grads = [ca.gradient(J, v).T for J in Js]
    Az, Bu = ca.jacobian(Fz, z), ca.jacobian(Fz, u)
    first = [Fz, _flat(Az), _flat(Bu), ca.vertcat(*Js), _flat(ca.vertcat(*grads))]
    H = sum(sg[i] * 2 * ca.mtimes(jac[i].T, ca.mtimes(ca.diag(wts[i]), jac[i])) for i in range(no))
    if exact:
        H = H + ca.hessian(sum(se[i] * Js[i] for i in range(no)) - ca.dot(lam, Fz), v)[0]
    full = first + [_flat(H)]
    for j in cones:
        sw = ca.sqrt(wts[j])
        full += [sw * res[j], _flat(ca.diag(sw) @ jac[j])]
    probe = sum(ca.sum1(ca.sum2(x * zero)) for x in (first[3], first[4], full[5]))
    full += [ca.mtimes(Az.T, lam), ca.mtimes(Bu.T, lam), probe, ca.mmax(ca.densify(ca.fabs(ca.diag(H))))]
    return ca.Function("stage", [z, u, p, lam, se, sg, zero, *wts], full)


def _terminal_function(ocp: OCP, cones: tuple[int, ...], exact: bool) -> ca.Function:
    """Outputs J_i,N, ∇J_i,N, H_N, [cone rows] of the terminal stage."""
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
    return ca.Function("terminal", [z, p, se, sg], [ca.vertcat(*fullN)])


def _horizon(ocp: OCP, name: str, stage: ca.Function, term: ca.Function, lbw: np.ndarray, ubw: np.ndarray,
             jit: bool) -> Compiled:
    """(w, P, Λ, σ_e, σ_g, x̂, λ_b, c_w, 0) → (g, A, B, J, ∇J (n × n_obj), the other stage outputs with one column
    per stage, the terminal outputs, kkt.residual_outputs, the finiteness probe, the diagonal's scale).

    g = (z_0 − x̂, z_{k+1} − F_k). Each stage output's buffer reshaped (N, width) is its stage rows. In CasADi's
    virtual machine the stages are inlined; compiled (``jit``), the stage function is called in a loop (its map),
    so that the C code holds one stage and the part that joins them, not N stages: measured at N = 10, the
    inlined code (45k lines) compiled in 13 s, the stage (5k) in 1.3 s; the inlined code's compile time and
    memory grow faster than N (16 min and 7.8 GB of compiler memory at N = 80).
    """
    N, nx, nu, npar, no = ocp.N, ocp.nx, ocp.nu, ocp.np_stage, len(ocp.objectives)
    nv = nx + nu
    weights = [np.array([o.stage_weight[k] for k in range(N)], dtype=float).T for o in ocp.objectives]
    join = _join(ocp, term, lbw, ubw)
    X = ca.MX if jit else ca.SX
    w, x0 = X.sym("w", N * nv + nx), X.sym("x0", nx)
    P, Lam = X.sym("P", npar, N + 1), X.sym("Lam", nx, N + 1)
    se, sg, lam_b, cw = X.sym("se", no), X.sym("sg", no), X.sym("lam_b", N * nv + nx), X.sym("cw", no)
    zero = X.sym("zero")
    if jit:
        V = ca.reshape(w[: N * nv], nv, N)
        columns = stage.map(N)(V[:nx, :], V[nx:, :], P[:, :N], Lam[:, 1:], se, sg, zero, *weights)
    else:
        outs = [stage(w[k * nv : k * nv + nx], w[k * nv + nx : (k + 1) * nv], P[:, k], Lam[:, k + 1], se, sg, zero,
                      *[W[:, k] for W in weights]) for k in range(N)]
        columns = [ca.horzcat(*[o[i] for o in outs]) for i in range(stage.n_out())]
    T = term(w[N * nv :], P[:, N], se, sg)
    g, J, G, *kkt, probe, hdiag = join(w, Lam, x0, lam_b, cw, zero, columns[0], *columns[3:5], *columns[-4:], T)
    return Compiled(name, [w, P, Lam, se, sg, x0, lam_b, cw, zero],
                    [g, *columns[1:3], J, G, *columns[5:-4], T, *kkt, probe, hdiag], jit=jit)


def _join(ocp: OCP, term: ca.Function, lbw: np.ndarray, ubw: np.ndarray) -> ca.Function:
    """(w, Λ, x̂, λ_b, c_w, 0, the stages' F, J_i, ∇J_i, Aᵀλ, Bᵀλ, probes and max |diag H| with one column per
    stage, the terminal outputs) → (g, J, ∇J, kkt.residual_outputs, the probe, the diagonal's scale): what joins
    the stages."""
    N, nx, nu, no = ocp.N, ocp.nx, ocp.nu, len(ocp.objectives)
    nv = nx + nu
    w, x0, Lam = ca.SX.sym("w", N * nv + nx), ca.SX.sym("x0", nx), ca.SX.sym("Lam", nx, N + 1)
    lam_b, cw, zero = ca.SX.sym("lam_b", N * nv + nx), ca.SX.sym("cw", no), ca.SX.sym("zero")
    F, AtL, BtL = ca.SX.sym("F", nx, N), ca.SX.sym("AtL", nx, N), ca.SX.sym("BtL", nu, N)
    Js, grads = ca.SX.sym("J", no, N), ca.SX.sym("grad", nv * no, N)
    probes, diagonals = ca.SX.sym("probe", 1, N), ca.SX.sym("diag", 1, N)
    T = ca.SX.sym("T", term.size1_out(0))
    g = ca.vertcat(w[:nx] - x0, *[w[(k + 1) * nv : (k + 1) * nv + nx] - F[:, k] for k in range(N)])
    # The stage outputs are row-major: their column-major reshape is the transpose.
    G = ca.vertcat(*[ca.reshape(grads[:, k], nv, no) for k in range(N)], ca.reshape(T[no : no + no * nx], nx, no))
    kkt = residual_outputs(G, [AtL[:, k] for k in range(N)], [BtL[:, k] for k in range(N)], Lam, lam_b, w, g, cw,
                           lbw, ubw)
    # J = Σ_k J_k + J_N summed left to right, as numpy sums the rows of an (N, n_obj) array.
    J = Js[:, 0]
    for k in range(1, N):
        J = J + Js[:, k]
    J = J + T[:no]
    # The stages' probes and the terminal J_N and ∇J_N: 0 where all are finite, NaN otherwise.
    probe = ca.sum2(probes) + ca.sum1(T[: no + no * nx] * zero)
    # The scale of the active bounds' curvature (convexify.exact_qp_hessian): max(1, |diagonal entries of H_k, H_N|).
    nN = no + no * nx
    hdiag = ca.fmax(1.0, ca.mmax(ca.vertcat(diagonals.T, *[ca.fabs(T[nN + i * nx + i]) for i in range(nx)])))
    return ca.Function("sqp_join", [w, Lam, x0, lam_b, cw, zero, F, Js, grads, AtL, BtL, probes, diagonals, T],
                       [g, J, G, *kkt, probe, hdiag])


def _trial_function(ocp: OCP, lbw: np.ndarray, ubw: np.ndarray, jit: bool) -> Compiled:
    """(w, d, α, x̂, P) → (J, g) at the trial point w + αd clipped to the bounds: what the line search needs."""
    N, nx, nu, npar = ocp.N, ocp.nx, ocp.nu, ocp.np_stage
    nv = nx + nu
    w, d, alpha = ca.SX.sym("w", N * nv + nx), ca.SX.sym("d", N * nv + nx), ca.SX.sym("alpha")
    x0, P = ca.SX.sym("x0", nx), ca.SX.sym("P", npar, N + 1)
    t = [w[i] + alpha * d[i] for i in range(w.shape[0])]
    for i in range(len(t)):  # as np.clip, NaN kept
        if np.isfinite(lbw[i]):
            t[i] = ca.if_else(t[i] < float(lbw[i]), float(lbw[i]), t[i])
        if np.isfinite(ubw[i]):
            t[i] = ca.if_else(t[i] > float(ubw[i]), float(ubw[i]), t[i])
    wt = ca.vertcat(*t)
    Z = ca.horzcat(*[wt[k * nv : k * nv + nx] for k in range(N + 1)])
    U = ca.horzcat(*[wt[k * nv + nx : (k + 1) * nv] for k in range(N)])
    J = ca.vertcat(*ocp.objective_expressions(Z, U, P))
    g = ca.vertcat(Z[:, 0] - x0, *[Z[:, k + 1] - ocp.dynamics(Z[:, k], U[:, k]) for k in range(N)])
    return Compiled("sqp_trial", [w, d, alpha, x0, P], [J, g], jit=jit)


def _rollout_function(ocp: OCP, jit: bool) -> Compiled:
    """(x̂, U) → Z (nx × N+1): the states the inputs give from x̂ under the model's dynamics."""
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    x0, U = ca.SX.sym("x0", nx), ca.SX.sym("U", nu, N)
    Z = [x0]
    for k in range(N):
        Z.append(ocp.dynamics(Z[-1], U[:, k]))
    return Compiled("sqp_rollout", [x0, U], [ca.horzcat(*Z)], jit=jit)


def _rows(sp: ca.Sparsity) -> tuple[int, ...]:
    """The structurally nonzero entries of a column vector (the row-major entries of a flattened block)."""
    return tuple(int(i) for i in sp.row())


@dataclass(frozen=True)
class SolveData:
    """What one solve is about: the model, x̂, P (N+1, np), weights c, bounded objectives j and their δ_j."""

    model: "Model"
    x0: np.ndarray
    P: np.ndarray
    c: np.ndarray
    bounded: tuple[int, ...]
    delta: np.ndarray


class Model:
    """CasADi functions of one (OCP, bounded objectives, Hessian kind), each one call per iteration."""

    def __init__(self, ocp: OCP, cones: tuple[int, ...], exact: bool, jit: bool = False) -> None:
        self.cones, self.exact = cones, exact
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        self.N, self.nx, self.nu, self.nv = N, nx, nu, nx + nu
        self.n = N * self.nv + nx
        self.n_eq = (N + 1) * nx
        self.no = len(ocp.objectives)
        self.iz = np.array([np.arange(k * self.nv, k * self.nv + nx) for k in range(N + 1)])
        self.iu = np.array([np.arange(k * self.nv + nx, (k + 1) * self.nv) for k in range(N)])
        self.lbw, self.ubw = self._bounds(ocp)
        stage_full = _stage_function(ocp, cones, exact)
        term_full = _terminal_function(ocp, cones, exact)
        self._full = compiled_or_inlined(
            lambda mapped: _horizon(ocp, "sqp_full", stage_full, term_full, self.lbw, self.ubw, mapped), jit)
        self._trial = _trial_function(ocp, self.lbw, self.ubw, jit)
        self._rollout = _rollout_function(ocp, jit)
        self._zero = np.zeros(self.n)
        self._zero.flags.writeable = False
        # Structural nonzeros of ∂F/∂z and ∂F/∂u (row-major flat indices): exact zeros of every A_k, B_k.
        self.a_pattern, self.b_pattern = _rows(stage_full.sparsity_out(1)), _rows(stage_full.sparsity_out(2))
        # The Gauss-Newton blocks' sparsity is fixed (the exact ones are made dense by the convexification).
        self.h_pattern = None if exact else _rows(stage_full.sparsity_out(5))
        self.hn_pattern = None if exact else tuple(i - (self.no + self.no * nx) for i in _rows(term_full.sparsity_out(0))
                                                   if 0 <= i - (self.no + self.no * nx) < nx * nx)
        self.riccati = riccati_for(N, nx, nu, jit, self.a_pattern, self.b_pattern) if exact else None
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

    def trial(self, w: np.ndarray, d: np.ndarray, alpha: float, x0: np.ndarray,
              P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J, g (N+1, nx)) at w + αd clipped to the bounds (as Iteration._take_step keeps its iterates)."""
        J, g = self._trial.flat(w, d, alpha, x0, P.ravel())
        return J.copy(), g.reshape(self.N + 1, self.nx).copy()

    def values(self, w: np.ndarray, x0: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J, g (N+1, nx)) at w itself (inside its bounds), without derivatives: the trial function at α = 0."""
        return self.trial(w, self._zero, 0.0, x0, P)

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States (N+1, nx) that the inputs U (N, nu) give from x̂."""
        return np.ascontiguousarray(self._rollout(x0, U.T)[0].T)

    def evaluate(self, w: np.ndarray, x0: np.ndarray, P: np.ndarray, lam: np.ndarray, se: np.ndarray,
                 sg: np.ndarray, lam_b: np.ndarray, cw: np.ndarray) -> Evaluation:
        """Values, derivatives, Hessian blocks at w, and the KKT residual's parts at (w, λ, λ_b), cw = c + Σ ν_j e_j."""
        N, nx, nu, nv, no = self.N, self.nx, self.nu, self.nv, self.no
        out = self._full.flat(w, P.ravel(), lam.ravel(), se, sg, x0, lam_b, cw, 0.0)
        # The buffers are the function's own: what the Evaluation keeps is copied.
        g, A, B, J, G, T = out[0], out[1], out[2], out[3].copy(), out[4].reshape(no, -1).copy(), out[-6]
        ev = Evaluation(J, G, g.reshape(N + 1, nx).copy(), A.reshape(N, nx, nx).copy(), B.reshape(N, nx, nu).copy(),
                        kkt=out[-5].copy(), active=out[-4] > 0.5, centre=out[-3].copy(),
                        finite=bool(out[-2][0] == 0.0), hdiag=float(out[-1][0]))
        self._hessian_blocks(ev, out[5:-6], T[no + no * nx :])
        return ev

    def _hessian_blocks(self, ev: Evaluation, stage: list[np.ndarray], T: np.ndarray) -> None:
        """H, H_N and the cone rows from the outputs after the first-order ones (T: the terminal ones left)."""
        N, nx, nv = self.N, self.nx, self.nv
        ev.H = stage[0].reshape(N, nv, nv).copy()
        ev.HN = T[: nx * nx].reshape(nx, nx).copy()
        t = nx * nx
        ev.cone_r, ev.cone_J, ev.cone_JN = [], [], []
        for j, (nr, nrN) in enumerate(self.nr):
            r, Jr = stage[1 + 2 * j], stage[2 + 2 * j]
            ev.cone_J.append(Jr.reshape(N, nr, nv).copy())
            rN, JN = T[t : t + nrN], T[t + nrN : t + nrN + nrN * nx].reshape(nrN, nx)
            t += nrN + nrN * nx
            ev.cone_r.append(np.concatenate([r, rN]))
            ev.cone_JN.append(JN.copy())
