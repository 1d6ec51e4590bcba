"""SQP on the multiple-shooting OCP: exact or Gauss-Newton Hessian, filter line search, RTI.

Variables w = (z_0, u_0, …, z_N) as in the IPOPT backend; constraints z_0 = x̂, z_{k+1} = F(z_k, u_k),
the input/state bounds and, for LO stage 2 (18b) with (20), J_j ≤ δ_j. Each iteration solves the
subproblem of solvers/qp.py with

* the exact Hessian of L = Σ c_i J_i + Σ ν_j (J_j − δ_j) + λᵀ g, made convex without changing the
  QP on its feasible set when the reduced Hessian is positive definite (the Riccati-based,
  sparsity-preserving convexification of _riccati_convexify), and with its stage blocks
  mirrored (|eigenvalue|) or clipped where it is not (far from a solution);
  or the Gauss-Newton matrix Σ (c_i + ν_i) 2 J_rᵀ W J_r ("gauss-newton", the RTI default);
* J_j ≤ δ_j either as the second-order cone ‖W^{1/2}(r + J_r d)‖² ≤ δ (the Gauss-Newton model of
  J_j; with Clarabel) or linearised, J_j + ∇J_jᵀ d ≤ δ (PIQP, OSQP; and with the exact Hessian
  after the cone phase, once the KKT residual is below cone_switch, for fast local convergence).

Globalisation: the filter line search of Wächter and Biegler (2006) with one second-order
correction (option: a non-monotone ℓ1-merit line search). Termination on the KKT residual,
scaled like IPOPT's (tol, default 1e-8). Mode "rti": one Gauss-Newton QP from the guess (the
shifted previous solution), full step.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from typing import Any, Callable

import casadi as ca
import numpy as np
from scipy.linalg.lapack import dposv as _dposv

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from problems.validate import choice, flag, integer, number, tolerance
from solvers.qp import QPData, QPStructure, make_qp
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, Stat, Variant, register
from solvers.result import SolveResult

QP_KINDS = ("clarabel", "piqp", "cvxpy-clarabel", "cvxpy-piqp", "cvxpy-osqp")
CONE_KINDS = ("clarabel", "cvxpy-clarabel")  # QP solvers that take a second-order cone

@dataclass(frozen=True)
class SQPOptions(Options):
    mode: str = option("converged", lambda k, v: choice(k, v, ("converged", "rti")),
                       "converged SQP, or one Gauss-Newton QP per step (real-time iteration)")
    tol: float = option(1e-8, tolerance, "KKT residual, scaled as IPOPT's")
    max_iter: int = option(100, lambda k, v: integer(k, v, 1, 100_000), "iteration limit")
    acceptable_tol: float = option(1e-6, tolerance, "as IPOPT's: acceptable_iter iterates below it end as success")
    acceptable_iter: int = option(15, lambda k, v: integer(k, v, 0, 100_000), "see acceptable_tol")
    hessian: str = option("auto", lambda k, v: choice(k, v, ("auto", "exact", "gauss-newton")),
                          "auto: exact, Gauss-Newton in rti")
    convexify: str = option("mirror", lambda k, v: choice(k, v, ("mirror", "clip")), "block fallback")
    globalization: str = option("filter", lambda k, v: choice(k, v, ("filter", "l1-merit")), "line search")
    min_eig: float = option(1e-8, lambda k, v: number(k, v, positive=True), "floor of the convexified eigenvalues")
    objective_bound: str = option("auto", lambda k, v: choice(k, v, ("auto", "cone", "linear")),
                                  "J_j ≤ δ_j as a cone (auto: where the QP solver has one) or linearised")
    cone_switch: float = option(1e-3, lambda k, v: number(k, v, nonneg=True),
                                "KKT residual below which the linearised bound replaces the cone")
    qp_tol: float = option(0.0, lambda k, v: number(k, v, nonneg=True), "0: tol/10 within [1e-10, 1e-9]")
    jit: bool = option(False, flag, "compile the derivative functions to C (cached on disk)")
    qp_max_iter: int = option(200, lambda k, v: integer(k, v, 1, 100_000), "QP iteration limit")


S_MAX = 100.0  # IPOPT's s_max in the scaling of the dual residual


def _flat(M: ca.SX) -> ca.SX:
    """Row-major entries of M: a C-order numpy reshape gives M back."""
    return ca.vec(M.T)


@dataclass
class _Eval:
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


class _Flat:
    """A CasADi function of one flat input and one flat output, called through its buffers.

    The inputs are given as numpy arrays with rows per stage (their C-order ravel is the
    column-major vec of the symbolic columns-per-stage matrices); no DM is created per call.
    """

    def __init__(self, inputs: list[ca.SX], output: ca.SX, jit: bool) -> None:
        sizes = [x.numel() for x in inputs]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        v = ca.SX.sym("v", int(offsets[-1]))
        parts = [ca.reshape(v[offsets[i] : offsets[i + 1]], x.shape) for i, x in enumerate(inputs)]
        expr = ca.densify(ca.Function("f", inputs, [output])(*parts))  # the buffer holds nonzeros only
        # The generated C and the library go to the temporary directory and are removed after loading.
        opts = {"jit": True, "compiler": "shell", "jit_cleanup": True,
                "jit_options": {"flags": ["-O1"], "verbose": False, "directory": tempfile.gettempdir(), "cleanup": True},
                } if jit else {}
        self.function = ca.Function("flat", [v], [expr], opts)
        self.slices = [slice(int(a), int(b)) for a, b in zip(offsets[:-1], offsets[1:])]
        self.inp = np.zeros(int(offsets[-1]))
        self.out = np.zeros(expr.numel())
        self.n_stage = 0
        self._buffer, self._trigger = self.function.buffer()
        self._buffer.set_arg(0, memoryview(self.inp))
        self._buffer.set_res(0, memoryview(self.out))

    def __call__(self, *arrays: np.ndarray) -> np.ndarray:
        for sl, a in zip(self.slices, arrays):
            self.inp[sl] = np.ravel(a)
        self._trigger()
        return self.out.copy()


class _Model:
    """CasADi functions of one (OCP, bounded objectives, Hessian kind), each one call per iteration."""

    def __init__(self, ocp: OCP, cones: tuple[int, ...], exact: bool, jit: bool = False) -> None:
        self.ocp, self.cones, self.exact = ocp, cones, exact
        N, nx, nu, npar = ocp.N, ocp.nx, ocp.nu, ocp.np_stage
        self.N, self.nx, self.nu, self.nv = N, nx, nu, nx + nu
        self.n = N * self.nv + nx
        no = len(ocp.objectives)
        self.no = no
        self.iz = np.array([np.arange(k * self.nv, k * self.nv + nx) for k in range(N + 1)])
        self.iu = np.array([np.arange(k * self.nv + nx, (k + 1) * self.nv) for k in range(N)])
        z, u, p, lam = ca.SX.sym("z", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar), ca.SX.sym("lam", nx)
        se, sg = ca.SX.sym("se", no), ca.SX.sym("sg", no)
        v = ca.vertcat(z, u)
        wts = [ca.SX.sym(f"W{i}", o.stage_weight.shape[1]) for i, o in enumerate(ocp.objectives)]
        Fz = ocp.dynamics(z, u)
        res = [o.stage_residual(z, u, p) for o in ocp.objectives]
        Js = [ca.dot(w * r, r) for w, r in zip(wts, res)]
        jac = [ca.jacobian(r, v) for r in res]
        grads = [ca.gradient(J, v).T for J in Js]
        # Stage outputs, one column per stage: F, A, B, J_i, ∇J_i, [H], [W^{1/2} r_j, W^{1/2} J_r,j].
        first = [Fz, _flat(ca.jacobian(Fz, z)), _flat(ca.jacobian(Fz, u)), ca.vertcat(*Js), _flat(ca.vertcat(*grads))]
        gn = sum(sg[i] * 2 * ca.mtimes(jac[i].T, ca.mtimes(ca.diag(wts[i]), jac[i])) for i in range(no))
        H = gn
        if exact:
            H = H + ca.hessian(sum(se[i] * Js[i] for i in range(no)) - ca.dot(lam, Fz), v)[0]
        full = first + [_flat(H)]
        for j in cones:
            sw = ca.sqrt(wts[j])
            full += [sw * res[j], _flat(ca.diag(sw) @ jac[j])]
        stage_in = [z, u, p, lam, se, sg, *wts]
        stage_full = ca.Function("stage", stage_in, [ca.vertcat(*full)])
        stage_first = ca.Function("stage1", stage_in, [ca.vertcat(*first)])
        # Terminal: J_i,N, ∇J_i,N, [H_N], [cone rows].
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
        term_full = ca.Function("terminal", [z, p, se, sg], [ca.vertcat(*fullN)])
        term_first = ca.Function("terminal1", [z, p, se, sg], [ca.vertcat(*firstN)])
        # The horizon: one SX function per output set, stages inlined.
        Z, U = ca.SX.sym("Z", nx, N + 1), ca.SX.sym("U", nu, N)
        P, Lam = ca.SX.sym("P", npar, N + 1), ca.SX.sym("Lam", nx, N)
        args = [Z, U, P, Lam, se, sg]

        def horizon(stage: ca.Function, term: ca.Function) -> _Flat:
            cols = [stage(Z[:, k], U[:, k], P[:, k], Lam[:, k], se, sg, *[o.stage_weight[k] for o in ocp.objectives])
                    for k in range(N)]
            flat = _Flat(args, ca.vertcat(ca.vec(ca.horzcat(*cols)), term(Z[:, N], P[:, N], se, sg)), jit)
            flat.n_stage = stage.size1_out(0)
            return flat

        self._full = horizon(stage_full, term_full)
        self._first = horizon(stage_first, term_first)
        Jsum = ca.vertcat(*ocp.objective_expressions(Z, U, P))
        Fs = ca.horzcat(*[ocp.dynamics(Z[:, k], U[:, k]) for k in range(N)])
        self._values = _Flat([Z, U, P], ca.vertcat(Jsum, ca.vec(Fs)), False)
        self.nr = [(ocp.objectives[j].stage_weight.shape[1], len(ocp.objectives[j].terminal_weight)) for j in cones]

    # -- numeric ----------------------------------------------------------------------
    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return w[self.iz], w[self.iu]

    def values(self, w: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J, F) with F (N, nx)."""
        Z, U = self.split(w)
        out = self._values(Z, U, P)
        return out[: self.no], out[self.no :].reshape(self.N, self.nx)

    def evaluate(self, w: np.ndarray, x0: np.ndarray, P: np.ndarray, lam: np.ndarray, se: np.ndarray,
                 sg: np.ndarray, hessian: bool = True) -> _Eval:
        N, nx, nu, nv, no = self.N, self.nx, self.nu, self.nv, self.no
        Z, U = self.split(w)
        fun = self._full if hessian else self._first
        out = fun(Z, U, P, lam[1:], se, sg)
        S, T = out[: fun.n_stage * N].reshape(N, fun.n_stage), out[fun.n_stage * N :]
        o = 0

        def take(width: int, shape: tuple) -> np.ndarray:
            nonlocal o
            block = S[:, o : o + width].reshape(N, *shape)
            o += width
            return block

        F, A, B = take(nx, (nx,)), take(nx * nx, (nx, nx)), take(nx * nu, (nx, nu))
        Jk, Gk = take(no, (no,)), take(no * nv, (no, nv))
        J = Jk.sum(axis=0) + T[:no]
        G = np.concatenate([Gk.transpose(1, 0, 2).reshape(no, N * nv), T[no : no + no * nx].reshape(no, nx)], axis=1)
        g = np.vstack([Z[:1] - x0, Z[1:] - F])
        ev = _Eval(J, G, g, A, B)
        if hessian:
            ev.H = take(nv * nv, (nv, nv))
            t = no + no * nx
            ev.HN = T[t : t + nx * nx].reshape(nx, nx)
            t += nx * nx
            ev.cone_r, ev.cone_J, ev.cone_JN = [], [], []
            for nr, nrN in self.nr:
                r = take(nr, (nr,))
                ev.cone_J.append(take(nr * nv, (nr, nv)))
                rN, JN = T[t : t + nrN], T[t + nrN : t + nrN + nrN * nx].reshape(nrN, nx)
                t += nrN + nrN * nx
                ev.cone_r.append(np.concatenate([r.ravel(), rN]))
                ev.cone_JN.append(JN)
        return ev


def _convexify(H: np.ndarray, how: str, floor: float) -> np.ndarray:
    """Symmetric blocks with their eigenvalues mirrored (|λ|) or clipped, and floored at ``floor``."""
    w, V = np.linalg.eigh(H)
    w = np.maximum(np.abs(w) if how == "mirror" else w, floor)
    return (V * w[..., None, :]) @ np.swapaxes(V, -1, -2)


def _riccati_convexify(H: np.ndarray, HN: np.ndarray, A: np.ndarray, B: np.ndarray, b: np.ndarray,
                       floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Stage blocks made positive definite without changing the QP on its feasible set.

    The sparsity-preserving convexification of Verschueren et al. (2017): with e_{k+1} =
    C_k v_k + b_{k+1} (C_k = [A_k B_k], v_k = (d_z,k, d_u,k)), the term ½ eᵀ P_{k+1} e moves from
    block k+1 to block k as ½ v_kᵀ C_kᵀ P C_k v_k + (C_kᵀ P b_{k+1})ᵀ v_k, which leaves the objective
    unchanged wherever the dynamics rows hold (z_0 is fixed by its own row). P_k is the
    Riccati cost-to-go, so the blocks are M_k − diag(P_k, 0) with M_k = H_k + C_kᵀ P_{k+1} C_k (Schur
    complement ``floor``·I), positive definite exactly when every M_uu,k is, i.e. when the
    condensed (reduced) Hessian is: the exact Hessian is kept wherever the QP is convex on its
    feasible set. The equality multipliers of the modified QP differ by P_k d_z,k.
    Returns (H̃, H̃_N, Δq, P (N+1, nx, nx)), or None where some M_uu,k is not positive definite.
    """
    N, nx = A.shape[0], A.shape[1]
    eye = floor * np.eye(nx)
    C = np.concatenate([A, B], axis=2)
    Ht = H.copy()
    Ps = np.empty((N + 1, nx, nx))
    PCs = np.empty_like(C)
    Ps[N] = HN - eye
    for k in range(N - 1, -1, -1):
        PC = PCs[k] = Ps[k + 1] @ C[k]
        M = Ht[k]
        M += C[k].T @ PC
        Muz = M[nx:, :nx]
        chol, K, info = _dposv(M[nx:, nx:], Muz, lower=1)
        if info != 0 or np.min(np.diagonal(chol)) ** 2 < floor:
            return None
        P = M[:nx, :nx] - Muz.T @ K - eye
        P = Ps[k] = 0.5 * (P + P.T)  # rounding would make the recursion drift from symmetry
        M[:nx, :nx] -= P
        M[:nx, nx:] = Muz.T
    dq = np.einsum("kij,ki->kj", PCs, b[1:])
    return Ht, eye.copy(), dq.ravel(), Ps


class SQPSolver:
    """SQP backend; ``qp`` picks the subproblem solver (see solvers/qp.py)."""

    def __init__(self, name: str, options: SQPOptions, qp: str = "clarabel") -> None:
        if qp not in QP_KINDS:
            raise ScenarioError("solver", f"unknown QP solver {qp!r} (known: {', '.join(QP_KINDS)})")
        self.qp_kind = qp
        self.name = name
        self.options = options.as_dict()
        if self.options["objective_bound"] == "cone" and qp not in CONE_KINDS:
            raise ScenarioError("solver.objective_bound", f"{qp} takes no second-order cone: use 'linear'")
        hess = self.options["hessian"]
        if hess == "auto":
            hess = "gauss-newton" if self.options["mode"] == "rti" else "exact"
        self.exact = hess == "exact"
        self._models: dict[tuple, tuple] = {}
        self.capture: list | None = None  # set to a list to keep every (QPStructure, QPData, QPSolution)
        self.trace: list[tuple[float, float]] = []  # (KKT residual, step length) per iteration of the last solve
        self._qps: dict[tuple, tuple] = {}

    # -- structure (built once per OCP and set of bounded objectives) -----------------
    def _cone(self) -> bool:
        ob = self.options["objective_bound"]
        return ob == "cone" or (ob == "auto" and self.qp_kind in CONE_KINDS)

    def _model(self, ocp: OCP, cones: tuple[int, ...]) -> _Model:
        key = (id(ocp), cones, self.exact)
        if key not in self._models:
            self._models[key] = (ocp, _Model(ocp, cones, self.exact, self.options["jit"]))  # ocp kept so that its id stays unique
        return self._models[key][1]

    def _qp(self, ocp: OCP, cones: tuple[int, ...], n_linear: int, lbw: np.ndarray, ubw: np.ndarray):
        key = (id(ocp), cones, n_linear)
        if key not in self._qps:
            model = self._model(ocp, cones)
            s = QPStructure(ocp.N, ocp.nx, ocp.nu, tuple(np.nonzero(np.isfinite(lbw))[0]),
                            tuple(np.nonzero(np.isfinite(ubw))[0]), tuple(model.nr), n_linear)
            tol = self.options["qp_tol"] or max(1e-10, min(1e-9, 0.1 * self.options["tol"]))
            self._qps[key] = (ocp, make_qp(self.qp_kind, s, tol, self.options["qp_max_iter"]))
        return self._qps[key][1]

    @staticmethod
    def _bounds(ocp: OCP, model: _Model) -> tuple[np.ndarray, np.ndarray]:
        lbw, ubw = np.full(model.n, -np.inf), np.full(model.n, np.inf)
        lbx, ubx = ocp.state_bounds()
        lbw[model.iz[1:].ravel()], ubw[model.iz[1:].ravel()] = lbx, ubx
        lbw[model.iu.ravel()], ubw[model.iu.ravel()] = np.tile(ocp.lbu, ocp.N), np.tile(ocp.ubu, ocp.N)
        return lbw, ubw

    # -- solve --------------------------------------------------------------------------
    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """Solve min Σ c_i J_i s.t. the OCP constraints and J_j ≤ δ_j (18b, 20), from ``guess``."""
        start = time.perf_counter()
        try:
            return self._solve(ocp, np.asarray(x0, float), np.asarray(P, float), scal, guess, start)
        except (RuntimeError, np.linalg.LinAlgError, ValueError, ArithmeticError) as exc:
            status = f"error: {type(exc).__name__}: {exc}".splitlines()[0]
            return SolveResult.failure(self.name, ocp, guess, status, time.perf_counter() - start)

    def _solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess,
               start: float) -> SolveResult:
        opt = self.options
        bounded = tuple(j for j, _ in scal.bounds)
        delta = np.array([d for _, d in scal.bounds], dtype=float)
        cones = bounded if self._cone() else ()
        n_linear = 0 if cones else len(bounded)
        t_eval = t_qp = t_conv = 0.0
        t0 = time.perf_counter()
        model = self._model(ocp, cones)
        lbw, ubw = self._bounds(ocp, model)
        qp = self._qp(ocp, cones, n_linear, lbw, ubw)
        # Near a solution the cone hands over to the linearised bound (exact Hessian, fast local convergence).
        qp_local = self._qp(ocp, (), len(bounded), lbw, ubw) if cones and self.exact else qp
        build_s = time.perf_counter() - t0  # first call only: compilation and QP setup
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(P)) and np.all(np.isfinite(delta))
                and np.all(np.isfinite(guess.Z)) and np.all(np.isfinite(guess.U))):
            return SolveResult.failure(self.name, ocp, guess, "invalid_input: non-finite x0, P, bound or guess",
                                       time.perf_counter() - start)
        N, nx, no = ocp.N, ocp.nx, len(ocp.objectives)
        c = np.asarray(scal.weights, dtype=float)
        # Start: the guess with z_0 = x̂, projected onto the (linear) bounds so every step stays inside.
        w = np.empty(model.n)
        w[model.iz], w[model.iu] = guess.Z, guess.U
        w[model.iz[0]] = x0
        w = np.clip(w, lbw, ubw)
        lam = _multipliers(guess.lam_dyn, (N + 1, nx))
        lam_b = np.zeros(model.n)
        if guess.lam_u is not None and guess.lam_u.shape == model.iu.shape:
            lam_b[model.iu] = guess.lam_u
        if guess.lam_z is not None and guess.lam_z.shape == model.iz.shape:
            lam_b[model.iz[1:]] = guess.lam_z[1:]
        nu = np.zeros(len(bounded))
        if guess.nu is not None and len(guess.nu) == len(bounded):
            nu = np.maximum(np.asarray(guess.nu, float), 0.0)
        rti = opt["mode"] == "rti"
        mu = 0.0  # ℓ1 penalty
        history: list[tuple[float, float]] = []
        status, success, it, kkt = "max_iter", False, 0, np.inf
        ev, alpha, n_modified, n_acceptable = None, 0.0, 0, 0
        filt = _Filter()
        use_cone = bool(cones)
        self.trace = []
        while True:
            t0 = time.perf_counter()
            se, sg = self._sigmas(c, nu, bounded, cones)
            ev = model.evaluate(w, x0, P, lam, se, sg)
            t_eval += time.perf_counter() - t0
            if not (np.all(np.isfinite(ev.J)) and np.all(np.isfinite(ev.G)) and np.all(np.isfinite(ev.H))):
                status = "evaluation_failed: non-finite function or derivative"
                break
            if it == 0:
                # IPOPT's gradient-based objective scaling at the start, so that tol means the same.
                s_f = min(1.0, S_MAX / max(float(np.max(np.abs(c @ ev.G))), 1e-300))
                s_b = np.minimum(1.0, S_MAX / np.maximum(np.max(np.abs(ev.G[list(bounded)]), axis=1, initial=0.0),
                                                          1e-300))
                scale = (s_f, s_b)
            kkt = _kkt(model, ev, w, lbw, ubw, c, lam, lam_b, nu, bounded, delta, scale)
            self.trace.append((kkt, alpha))
            if use_cone and self.exact and alpha == 1.0 and kkt <= opt["cone_switch"]:
                use_cone = False
            if kkt <= opt["tol"] and not rti:
                status, success = "converged", True
                break
            n_acceptable = n_acceptable + 1 if kkt <= opt["acceptable_tol"] else 0
            if opt["acceptable_iter"] and n_acceptable >= opt["acceptable_iter"] and not rti:
                status, success = "acceptable", True
                break
            if it >= (1 if rti else opt["max_iter"]):
                break
            t0 = time.perf_counter()
            q = c @ ev.G

            def subproblem(b: np.ndarray, mirror: bool = False) -> tuple[QPData, np.ndarray | None, int]:
                if self.exact:
                    H, HN, qt, Ps, n_mod = self._exact_qp_hessian(ev, b, q, nu, bounded, cones if use_cone else (),
                                                                  mirror)
                else:
                    H, HN, qt, Ps, n_mod = ev.H, ev.HN, q, None, 0
                data = QPData(H=H, HN=HN, q=qt, A=ev.A, B=ev.B, b=b.ravel(), lb=lbw - w, ub=ubw - w)
                if use_cone:
                    data.cone_r, data.cone_J, data.cone_JN = ev.cone_r, ev.cone_J, ev.cone_JN
                    data.cone_t = [float(np.sqrt(max(d, 0.0))) for d in delta]
                elif bounded:
                    data.lin_g, data.lin_h = ev.G[list(bounded)], delta - ev.J[list(bounded)]
                return data, Ps, n_mod

            data, Ps, n_mod = subproblem(-ev.g)
            n_modified += n_mod
            t_conv += time.perf_counter() - t0
            qp_now = qp if use_cone or not cones else qp_local
            sol = qp_now.solve(data)
            if self.capture is not None:  # for cross-checks of the QP layer
                self.capture.append((qp_now.s, data, sol))
            t_qp += sol.time_s
            if not sol.success and use_cone and self.exact and not sol.status.endswith("Infeasible"):
                use_cone = False  # the cone subproblem ran into numerical trouble: go on with the linearised bound
                continue
            if not sol.success and self.exact and Ps is not None and "INFEASIBLE" not in sol.status.upper():
                # The Riccati-transformed blocks can be badly scaled (a large ν): retry with mirrored blocks.
                data, Ps, _ = subproblem(-ev.g, mirror=True)
                sol = qp_now.solve(data)
                t_qp += sol.time_s
            it += 1
            if not sol.success:
                status = f"qp_failed: {sol.status}"
                break
            y = sol.y.reshape(N + 1, nx)
            if Ps is not None:  # the multipliers of the unmodified QP
                y = y + np.einsum("kij,kj->ki", Ps, sol.d[model.iz])
            if rti:
                alpha = 1.0
            else:
                mu = max(mu, 1.1 * max(np.max(np.abs(y), initial=0.0), np.max(sol.nu, initial=0.0)) + 1e-8)
                t0 = time.perf_counter()
                if opt["globalization"] == "filter":

                    def correction(g_trial: np.ndarray):
                        """Second-order correction: the QP again with the defects at w + d subtracted."""
                        nonlocal t_qp
                        data_c, _, _ = subproblem(-ev.g - g_trial)  # same H, so the same P_k
                        sol_c = qp_now.solve(data_c)
                        t_qp += sol_c.time_s
                        return sol_c if sol_c.success else None

                    alpha, sol = filt.search(model, w, sol, P, x0, c, bounded, delta, ev, q, scale, correction)
                else:
                    alpha, history = _line_search(model, w, sol.d, P, x0, c, bounded, delta, ev, q, mu, history)
                t_eval += time.perf_counter() - t0
                if alpha is None and np.max(np.abs(sol.d)) <= TINY_STEP * (1.0 + np.max(np.abs(w))):
                    alpha = 1.0  # a step at rounding level: merit values cannot tell it apart (IPOPT: tiny step)
                if alpha is None:
                    acceptable = kkt <= opt["acceptable_tol"]
                    status, success = ("acceptable", True) if acceptable else ("line_search_failed", False)
                    break
            y = sol.y.reshape(N + 1, nx)  # of the step taken (the correction's, if that was taken)
            if Ps is not None:  # the multipliers of the unmodified QP
                y = y + np.einsum("kij,kj->ki", Ps, sol.d[model.iz])
            w = np.clip(w + alpha * sol.d, lbw, ubw)
            w[model.iz[0]] = x0  # d_z0 = 0 up to the QP's rounding: keep z_0 = x̂ exact
            lam = lam + alpha * (y - lam)
            lam_b = lam_b + alpha * (sol.lam_b - lam_b)
            nu = np.maximum(nu + alpha * (sol.nu - nu), 0.0)
            if rti:
                t0 = time.perf_counter()
                ev = model.evaluate(w, x0, P, lam, se, sg, hessian=False)
                t_eval += time.perf_counter() - t0
                kkt = _kkt(model, ev, w, lbw, ubw, c, lam, lam_b, nu, bounded, delta, scale)
                finite = np.all(np.isfinite(w)) and np.all(np.isfinite(ev.J))
                status, success = ("rti", True) if finite else ("evaluation_failed: non-finite iterate", False)
                break
        elapsed = time.perf_counter() - start
        Z, U = model.split(w)
        lam_z = np.zeros((N + 1, nx))
        lam_z[1:] = lam_b[model.iz[1:]]
        J = ev.J if ev is not None else np.full(no, np.nan)
        stats = {"qp_s": t_qp, "eval_s": t_eval, "convexify_s": t_conv,
                 "overhead_s": max(0.0, elapsed - build_s - t_qp - t_eval - t_conv),
                 "kkt": float(kkt), "build_s": build_s, "convexified_stages": float(n_modified)}
        return SolveResult(
            solver=self.name, status=status, success=success, Z=Z, U=U, J=np.array(J, float),
            objective=float(np.dot(c, J)), iterations=it, solve_time_s=elapsed,
            lam_dyn=lam, lam_u=lam_b[model.iu].copy(), lam_z=lam_z, nu=nu.copy(), stats=stats,
        )

    def _sigmas(self, c: np.ndarray, nu: np.ndarray, bounded: tuple, cones: tuple) -> tuple[np.ndarray, np.ndarray]:
        """Weights of the exact (se) and Gauss-Newton (sg) objective curvature in the Hessian blocks."""
        total = c.copy()
        for j, v in zip(bounded, nu):
            total[j] += v
        if self.exact:
            return total, np.zeros_like(c)
        sg = total.copy()
        for j, v in zip(bounded, nu):
            if j in cones:
                sg[j] -= v  # the cone carries ν · 2 J_rᵀ W J_r itself
        return np.zeros_like(c), sg

    def _exact_qp_hessian(self, ev: _Eval, b: np.ndarray, q: np.ndarray, nu: np.ndarray, bounded: tuple,
                          cones: tuple, mirror: bool = False) -> tuple:
        """Positive semidefinite blocks for the exact Hessian of the Lagrangian (see _riccati_convexify).

        With a cone, the cone itself carries ν · 2 J_rᵀ W J_r of the bounded objective: the blocks
        should hold the rest. When that rest is not convex on the feasible set, the blocks keep the
        whole Lagrangian Hessian (the cone's curvature then counts twice: a safe, slower step), and
        when even that is not, each block is mirrored. Returns (H, H_N, q, P or None, modified).
        """
        opt = self.options
        N, nv = ev.H.shape[0], ev.H.shape[1]
        candidates = []
        if cones:
            gn = sum(2.0 * v * np.einsum("kri,krj->kij", Jw, Jw) for v, Jw in zip(nu, ev.cone_J))
            gnN = sum(2.0 * v * JN.T @ JN for v, JN in zip(nu, ev.cone_JN))
            candidates.append((ev.H - gn, ev.HN - gnN))
        candidates.append((ev.H, ev.HN))
        for i, (H, HN) in enumerate([] if mirror else candidates):
            out = _riccati_convexify(H, HN, ev.A, ev.B, b, opt["min_eig"])
            if out is not None:
                Ht, HtN, dq, Ps = out
                qt = q.copy()
                qt[: N * nv] += dq
                return Ht, HtN, qt, Ps, i
        H, HN = candidates[-1]
        return (_convexify(H, opt["convexify"], opt["min_eig"]), _convexify(HN, opt["convexify"], opt["min_eig"]),
                q, None, len(candidates))


def _multipliers(a: np.ndarray | None, shape: tuple) -> np.ndarray:
    if a is None or np.shape(a) != shape or not np.all(np.isfinite(a)):
        return np.zeros(shape)
    return np.array(a, dtype=float)


def _kkt(model: _Model, ev: _Eval, w, lbw, ubw, c, lam, lam_b, nu, bounded, delta, scale: tuple) -> float:
    """max(stationarity / s_d, infeasibility, complementarity / s_c) of the problem with f scaled by s_f.

    s_d and s_c as in IPOPT; s_f = min(1, 100/‖∇f(w_start)‖∞) is IPOPT's gradient-based
    objective scaling (the objective bounds J_j ≤ δ_j are scaled alike by their gradients, s_b).
    """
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


ARMIJO = 1e-4
TINY_STEP = 1e-11  # relative to the iterate: below it, a step is taken without line search
MEMORY = 4  # ℓ1 merit: non-monotone reference, the worst merit of the last MEMORY accepted iterates
GAMMA_THETA, GAMMA_PHI, S_THETA, S_PHI = 1e-5, 1e-5, 1.1, 2.3  # the filter's constants, as in IPOPT
THETA_MAX = 1e4  # relative to max(1, θ_0), as IPOPT
BOUND_EXCESS = 1.0  # see _Filter.search


def _trial(model, w, d, alpha, P, x0, c, bounded, delta, s_b):
    """(f, θ, g, J) at w + αd: objective, violation ‖g‖₁ + Σ s_b max(0, J_j − δ_j), defects, objectives."""
    J, F = model.values(w + alpha * d, P)
    Z = (w + alpha * d)[model.iz]
    g = np.vstack([Z[:1] - x0, Z[1:] - F])
    return float(c @ J), _violation(J, g, bounded, delta, s_b), g, J


def _violation(J, g, bounded, delta, s_b) -> float:
    Jb = J[list(bounded)] if len(bounded) else np.zeros(0)
    return float(np.abs(g).sum() + (s_b * np.maximum(Jb - delta, 0.0)).sum())


class _Filter:
    """The filter line search of Wächter and Biegler (2006), without restoration phase.

    φ = s_f f (IPOPT's scaled objective), θ the constraint violation. A step is taken on the
    Armijo condition for φ when the iterate is nearly feasible and the step is a descent
    direction that dominates θ (switching condition); otherwise it must reduce θ or φ by a
    margin and not be dominated by the filter, which then grows.
    """

    def __init__(self) -> None:
        self.entries: list[tuple[float, float]] = []
        self.theta_max = self.theta_min = None

    def search(self, model, w, sol, P, x0, c, bounded, delta, ev, q, scale, correction=None):
        """(α, QP solution) of an acceptable step, or (None, sol); one second-order correction if α = 1 fails."""
        s_f, s_b = scale
        phi, theta = s_f * float(c @ ev.J), _violation(ev.J, ev.g, bounded, delta, s_b)
        if self.theta_max is None:
            self.theta_max, self.theta_min = THETA_MAX * max(1.0, theta), 1e-4 * max(1.0, theta)
        # Comparisons allow for rounding in φ (IPOPT's relative 10 ε_mach), or steps near the
        # solution, whose predicted decrease is below rounding, would never pass.
        tol_phi = 10 * np.finfo(float).eps * max(1.0, abs(phi))

        # The objective bounds are held near: a trial may not exceed δ_j by more than max(1, |δ_j|)
        # (or the start's excess). Starting at the J_1-optimum of LO stage 1, where ∇J_1 ≈ 0, the
        # linearised bound says nothing, and the filter alone lets J_1 run far above δ.
        excess0 = ev.J[list(bounded)] - delta if len(bounded) else np.zeros(0)
        cap = np.maximum(BOUND_EXCESS * np.maximum(1.0, np.abs(delta)), excess0)

        def within_bound(J_t: np.ndarray) -> bool:
            return not len(bounded) or bool(np.all(J_t[list(bounded)] - delta <= cap))

        def acceptable(alpha: float, d: np.ndarray, slope: float, f_t: float, theta_t: float) -> bool:
            phi_t = s_f * f_t
            if not (np.isfinite(phi_t) and np.isfinite(theta_t) and theta_t <= self.theta_max):
                return False
            if any(theta_t >= th and phi_t >= ph + tol_phi for th, ph in self.entries):
                return False
            switching = slope < 0 and alpha * (-slope) ** S_PHI > theta**S_THETA
            if theta <= self.theta_min and switching:
                return phi_t <= phi + ARMIJO * alpha * slope + tol_phi
            if theta_t <= (1 - GAMMA_THETA) * theta or phi_t <= phi - GAMMA_PHI * theta + tol_phi:
                self.entries.append(((1 - GAMMA_THETA) * theta, phi - GAMMA_PHI * theta))
                return True
            return False

        d = sol.d
        slope = s_f * float(q @ d)
        alpha = 1.0
        for i in range(40):
            f_t, theta_t, g_t, J_t = _trial(model, w, d, alpha, P, x0, c, bounded, delta, s_b)
            if within_bound(J_t) and acceptable(alpha, d, slope, f_t, theta_t):
                return alpha, sol
            if i == 0 and correction is not None and np.isfinite(theta_t):
                soc = correction(g_t)
                if soc is not None:
                    f_c, theta_c, _, J_c = _trial(model, w, soc.d, 1.0, P, x0, c, bounded, delta, s_b)
                    if within_bound(J_c) and acceptable(1.0, soc.d, slope, f_c, theta_c):
                        return 1.0, soc
            alpha *= 0.5
        return None, sol


def _line_search(model, w, d, P, x0, c, bounded, delta, ev, q, mu, history):
    """Backtracking on φ = f + μ (‖g‖₁ + Σ max(0, J_j − δ_j)); returns (α, history) or (None, history)."""
    ones = np.ones(len(bounded))
    f0, v0 = float(c @ ev.J), _violation(ev.J, ev.g, bounded, delta, ones)
    history = (history + [(f0, v0)])[-MEMORY:]
    ref = max(f + mu * v for f, v in history)
    slope = float(q @ d) - mu * v0
    alpha = 1.0
    for _ in range(40):
        f, v, _, _ = _trial(model, w, d, alpha, P, x0, c, bounded, delta, ones)
        phi = f + mu * v
        if np.isfinite(phi) and phi <= ref + ARMIJO * alpha * min(slope, 0.0):
            return alpha, history
        alpha *= 0.5
    return None, history


STATS = {
    "qp_s": Stat("s", "time inside the QP solver"),
    "eval_s": Stat("s", "time evaluating functions and derivatives (line search included)"),
    "convexify_s": Stat("s", "time making the Hessian blocks convex"),
    "overhead_s": Stat("s", "the rest of the solve: Python between the calls"),
    "kkt": Stat("-", "KKT residual at the returned iterate, scaled as IPOPT's"),
    "build_s": Stat("s", "time building functions and QP patterns (first solve of a problem only)"),
    "convexified_stages": Stat("-", "iterations whose Hessian needed a change to be convex"),
}
RTI = Variant("rti", {"mode": "rti"}, closed_loop_only=True,
              approximate="one Gauss-Newton QP per step from the shifted plan: not a converged solve")
_SQP_CAPABILITIES = Capabilities(objective_bounds=True, state_bounds=True, multipliers=True, rti=True)

for _qp, _method, _extra in (
    ("clarabel", "SQP, exact Hessian convexified, filter line search; QPs by Clarabel's native API", {}),
    ("piqp", "SQP, exact Hessian convexified, filter line search; QPs by PIQP's native sparse API", {}),
    ("cvxpy-clarabel", "the same SQP, QPs through cvxpy (DPP, built once) to Clarabel", {}),
    ("cvxpy-piqp", "the same SQP, QPs through cvxpy (DPP, built once) to PIQP", {}),
    ("cvxpy-osqp", "the same SQP, QPs through cvxpy to OSQP (ADMM)",
     {"agreement_tol": 1e-4, "default": False, "requires": ("osqp",),
      "not_default": "OSQP fails the SQP subproblems at its iteration limit (measured: 20 of 20 steps, ~1 s each)"}),
):
    register(Backend(
        name=f"sqp-{_qp}", method=_method, options=SQPOptions,
        factory=lambda name, options, qp=_qp: SQPSolver(name, options, qp),
        capabilities=_SQP_CAPABILITIES, stats=STATS,
        # The RTI variant is compared for the native QP interfaces; through cvxpy it would add only
        # the modelling layer's overhead, which the converged cvxpy runs already show.
        variants=(RTI,) if _qp in ("clarabel", "piqp") else (),
        **{"requires": (_qp.removeprefix("cvxpy-"),) if _qp.startswith("cvxpy-") else (_qp,), **_extra},
    ))
