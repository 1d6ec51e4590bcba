"""Condensing and expansion of the subproblem as two CasADi functions (no Python loop over the stages).

The states are eliminated by the dynamics rows, d_{z_0} = b_0, d_{z_{k+1}} = A_k d_{z_k} + B_k d_{u_k} + b_{k+1}:
d_{z_k} = Σ_{i<k} S_{k,i} d_{u_i} + t_k with S_{k,i} = A_{k−1}⋯A_{i+1} B_i and t the rollout of b. The condensed
Hessian comes from a backward recursion rather than the product Tᵀ H T (a third of its operations):
W_N = H_N, W_k = Q_k + A_kᵀ W_{k+1} A_k (Q, R, M the zz, uu, zu blocks of H_k), and

    H̄_{jj} = R_j + B_jᵀ W_{j+1} B_j,   H̄_{ij} = S_{j,i}ᵀ (M_j + A_jᵀ W_{j+1} B_j)   (i < j),

the gradient by p_N = q_N + H_N t_N, p_k = q_{z,k} + Q_k t_k + A_kᵀ p_{k+1}, q̄_j = q_{u,j} + M_jᵀ t_j + B_jᵀ p_{j+1},
a linear row g likewise (π_k = g_{z,k} + A_kᵀ π_{k+1}). The expansion rolls the input steps out to d and
recovers the sparse QP's equality multipliers backwards (condensed.py's module docstring). Each H_k is read
by its upper triangle, as the sparse solvers read it (pattern.hessian_triplets).

The structure's sparsity patterns (QPStructure.a_pattern … hn_pattern, the model's structural zeros) are
built in, so products with those zeros are never formed. Array layouts (inputs as the numpy arrays' C-order
ravel, which CasADi reads column-major): stage blocks side by side and transposed, as in
solvers/sqp/riccati.py. The functions are built once per QPStructure (and ``jit``) and shared; each
Condensing has its own buffers.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from solvers.compiled import Compiled, compiled_or_inlined
from solvers.sqp.qp.pattern import QPData, QPStructure, structural


def state_rows(s: QPStructure) -> tuple[np.ndarray, int]:
    """(rows, number fixed): the entries of (d_{z_0}, …, d_{z_N}) with a finite bound, the fixed ones first.

    z_0 has none (its step is b_0); the fixed ones (equal bounds) are the condensed QP's equality rows.
    """
    nx, nv = s.nx, s.nv
    iz = (np.arange(s.N + 1)[:, None] * nv + np.arange(nx)).ravel()
    bounded, fixed = np.zeros(s.n, bool), np.zeros(s.n, bool)
    bounded[list(s.finite_lb)] = bounded[list(s.finite_ub)] = True
    fixed[list(s.fixed)] = True
    rows = np.nonzero(bounded[iz])[0]
    rows = rows[rows >= nx]
    held = fixed[iz][rows]
    return np.concatenate([rows[held], rows[~held]]), int(np.sum(held))


class _Apply:
    """``apply(name, op, *args)``: op(*args) inlined (CasADi's virtual machine, SX), or compiled (MX) the call of a
    function of op, made once per name and argument sparsity. The condensing's products (a row of S, a column of
    H̄, a stage of the backward recursion) are such functions: the C code holds N small ones, not one of O(N²)
    statements (inlined, the condensing at N = 10 compiled in 46 s, against 3 s)."""

    def __init__(self, mx: bool) -> None:
        self.mx = mx
        self._functions: dict = {}

    def __call__(self, name: str, op, *args):
        if not self.mx:
            return op(*args)
        key = (name, *[(a.shape, tuple(a.sparsity().row()), tuple(a.sparsity().colind())) for a in args])
        if key not in self._functions:
            syms = [ca.SX.sym(f"a{i}", a.sparsity()) for i, a in enumerate(args)]
            out = op(*syms)
            many = isinstance(out, tuple)
            self._functions[key] = (ca.Function(f"{name}_{len(self._functions)}", syms, list(out) if many else [out]),
                                    many)
        fun, many = self._functions[key]
        out = fun.call(list(args))
        return tuple(out) if many else out[0]


class _Symbols:
    """The symbolic QP data of one structure and its stage blocks (H_k symmetric from the upper triangle)."""

    def __init__(self, s: QPStructure, X=ca.SX) -> None:
        N, nx, nu, nv = s.N, s.nx, s.nu, s.nv
        self.H, self.HN = X.sym("H", nv, nv * N), X.sym("HN", nx, nx)
        self.q, self.b = X.sym("q", s.n), X.sym("b", s.n_eq)
        self.At, self.Bt = X.sym("At", nx, nx * N), X.sym("Bt", nu, nx * N)
        self.data = [self.H, self.HN, self.q, self.At, self.Bt, self.b]
        # Block k of H holds H_kᵀ: its lower triangle is H_k's upper one.
        self.Hk = [structural(ca.tril2symm(ca.tril(self.H[:, k * nv : (k + 1) * nv])), s.h_pattern) for k in range(N)]
        self.HNs = structural(ca.tril2symm(ca.tril(self.HN)), s.hn_pattern)
        self.A = [structural(self.At[:, k * nx : (k + 1) * nx].T, s.a_pattern) for k in range(N)]
        self.B = [structural(self.Bt[:, k * nx : (k + 1) * nx].T, s.b_pattern) for k in range(N)]
        self.lin_g = X.sym("lin_g", s.n, s.n_linear)  # column l: the gradient of linear row l
        self.cones = []
        for j, (nr, nrN) in enumerate(s.cone_sizes):
            r, J, JN = X.sym(f"r{j}", N * nr + nrN), X.sym(f"J{j}", nv, nr * N), X.sym(f"JN{j}", nx, nrN)
            self.cones.append((r, [J[:, k * nr : (k + 1) * nr].T for k in range(N)], JN.T, [r, J, JN]))

    def cone_inputs(self) -> list:
        return [x for *_, xs in self.cones for x in xs]

    def z(self, v: ca.SX, k: int, s: QPStructure) -> ca.SX:
        return v[k * s.nv : k * s.nv + s.nx]

    def u(self, v: ca.SX, k: int, s: QPStructure) -> ca.SX:
        return v[k * s.nv + s.nx : (k + 1) * s.nv]


def _backward_stage(nx: int):
    """(W_{j+1}, p_{j+1}, H_j, A_j, B_j, t_j, q_z,j, q_u,j) → (H̄_jj, V_j, q̄_j, p_j, W_j) of the condensing."""

    def stage(W, p, H, A, B, t, qz, qu):
        Q, M, R = H[:nx, :nx], H[:nx, nx:], H[nx:, nx:]
        WB = ca.mtimes(W, B)
        Hjj = ca.triu2symm(ca.triu(R + ca.mtimes(B.T, WB)))  # exactly symmetric: the solvers read one triangle
        V = M + ca.mtimes(A.T, WB)
        qbar = qu + ca.mtimes(M.T, t) + ca.mtimes(B.T, p)
        p = qz + ca.mtimes(Q, t) + ca.mtimes(A.T, p)
        W = ca.triu2symm(ca.triu(Q + ca.mtimes(A.T, ca.mtimes(W, A))))
        return Hjj, V, qbar, p, W

    return stage


def _condense_function(s: QPStructure, jit: bool) -> Compiled:
    """(H, H_N, q, A, B, b, lb, ub, [lin_g, lin_h], [r, J, J_N per cone]) → the condensed QP's data.

    Outputs: H̄ (full, symmetric), q̄, the input bounds, the state rows G and their bounds (state_rows'
    order), [the linear rows and right-hand sides], [r̄, J̄ per cone].
    """
    N, nx, nu, nv = s.N, s.nx, s.nu, s.nv
    X = ca.MX if jit else ca.SX
    apply = _Apply(jit)
    x = _Symbols(s, X)
    lb, ub, lin_h = X.sym("lb", s.n), X.sym("ub", s.n), X.sym("lin_h", s.n_linear)
    A, B, Hk, q = x.A, x.B, x.Hk, x.q
    # Forward: t_k and S_{k,i} (i < k).
    t, S = [x.b[:nx]], [[]]
    for k in range(N):
        t.append(apply("affine", lambda a, v, c: ca.mtimes(a, v) + c, A[k], t[k], x.b[(k + 1) * nx : (k + 2) * nx]))
        S.append([apply("product", ca.mtimes, A[k], Ski) for Ski in S[k]] + [B[k]])
    # Backward: W_{j+1}, p_{j+1} → the blocks of column j, the gradient q̄_j.
    W, p = x.HNs, q[N * nv :] + ca.mtimes(x.HNs, t[N])
    blocks = [[None] * N for _ in range(N)]
    qbar = [None] * N
    for j in range(N - 1, -1, -1):
        blocks[j][j], V, qbar[j], p, W = apply("backward", _backward_stage(nx), W, p, Hk[j], A[j], B[j], t[j],
                                               x.z(q, j, s), x.u(q, j, s))
        for i in range(j):
            blocks[i][j] = apply("block", lambda a, v: ca.mtimes(a.T, v), S[j][i], V)
            blocks[j][i] = blocks[i][j].T
    iu = np.concatenate([np.arange(k * nv + nx, (k + 1) * nv) for k in range(N)])
    outputs = [ca.blockcat(blocks), ca.vertcat(*qbar), lb[iu], ub[iu]]
    # The state rows: row i of S_{k,·} with zeros from column block k on.
    rows, _ = state_rows(s)
    G, gl, gu = [], [], []
    zero = X(1, nu)
    for r in rows:
        k, i = divmod(int(r), nx)
        G.append(ca.horzcat(*[Ski[i, :] for Ski in S[k]], *[zero] * (N - k)))
        gl.append(lb[k * nv + i] - t[k][i])
        gu.append(ub[k * nv + i] - t[k][i])
    outputs += [ca.vertcat(X(0, N * nu), *G), ca.vertcat(X(0, 1), *gl), ca.vertcat(X(0, 1), *gu)]
    inputs = [*x.data, lb, ub]
    if s.n_linear:
        lin_G, lin_c = [], []
        for l in range(s.n_linear):
            g = x.lin_g[:, l]
            pi, row = g[N * nv :], [None] * N
            const = ca.dot(pi, t[N])
            for i in range(N - 1, -1, -1):
                row[i] = (x.u(g, i, s) + ca.mtimes(B[i].T, pi)).T
                pi = x.z(g, i, s) + ca.mtimes(A[i].T, pi)
                const += ca.dot(x.z(g, i, s), t[i])
            lin_G.append(ca.horzcat(*row))
            lin_c.append(const)
        outputs += [ca.vertcat(*lin_G), lin_h - ca.vertcat(*lin_c)]
        inputs += [x.lin_g, lin_h]
    for (r, J, JN, _), (nr, nrN) in zip(x.cones, s.cone_sizes):
        rows_c, rbar = [], []
        for k in range(N + 1):
            Jz, Ju = (J[k][:, :nx], J[k][:, nx:]) if k < N else (JN, None)
            blocks_k = [apply("cone_block", ca.mtimes, Jz, Ski) for Ski in S[k]] + ([Ju] if k < N else [])
            rows_c.append(ca.horzcat(*blocks_k, *[X(Jz.shape[0], nu)] * (N - len(blocks_k))))
            rbar.append(r[k * nr : k * nr + (nr if k < N else nrN)] + ca.mtimes(Jz, t[k]))
        outputs += [ca.vertcat(*rbar), ca.vertcat(*rows_c)]
    inputs += x.cone_inputs()
    return Compiled(f"sqp_condense_{N}_{nx}_{nu}", inputs, outputs, jit=jit)


def _expand_function(s: QPStructure, jit: bool) -> Compiled:
    """(δu, λ_u, λ_rows, ν, H, H_N, q, A, B, b, [lin_g], [r, J, J_N per cone]) → (d, y, λ_b) of the sparse QP."""
    N, nx, nu, nv = s.N, s.nx, s.nu, s.nv
    x = _Symbols(s)
    rows, _ = state_rows(s)
    du, lam_u = ca.SX.sym("du", N * nu), ca.SX.sym("lam_u", N * nu)
    lam_rows, nu_b = ca.SX.sym("lam_rows", len(rows)), ca.SX.sym("nu", len(s.cone_sizes) + s.n_linear)
    A, B = x.A, x.B
    dz = [x.b[:nx]]
    for k in range(N):
        dz.append(ca.mtimes(A[k], dz[k]) + ca.mtimes(B[k], du[k * nu : (k + 1) * nu]) + x.b[(k + 1) * nx : (k + 2) * nx])
    v = [ca.vertcat(dz[k], du[k * nu : (k + 1) * nu]) for k in range(N)]
    d = ca.vertcat(*v, dz[N])
    lam = [ca.SX(1, 1)] * s.n  # structural zeros where no bound holds
    for k in range(N):
        for i in range(nu):
            lam[k * nv + nx + i] = lam_u[k * nu + i]
    for m, r in enumerate(rows):
        k, i = divmod(int(r), nx)
        lam[k * nv + i] = lam_rows[m]
    lam_b = ca.vertcat(*lam)
    # ρ: the gradient of the Lagrangian without the dynamics rows, at d.
    rho = x.q + lam_b + ca.vertcat(*[ca.mtimes(x.Hk[k], v[k]) for k in range(N)], ca.mtimes(x.HNs, dz[N]))
    for j, (r, J, JN, _) in enumerate(x.cones):
        nr = s.cone_sizes[j][0]
        parts = []
        for k in range(N):
            e = r[k * nr : (k + 1) * nr] + ca.mtimes(J[k], v[k])
            parts.append(ca.mtimes(J[k].T, e))
        eN = r[N * nr :] + ca.mtimes(JN, dz[N])
        rho += 2.0 * nu_b[j] * ca.vertcat(*parts, ca.mtimes(JN.T, eN))
    if s.n_linear:
        rho += ca.mtimes(x.lin_g, nu_b[len(s.cone_sizes) :])
    y = [None] * (N + 1)
    y[N] = -rho[N * nv :]
    for k in range(N - 1, -1, -1):
        y[k] = ca.mtimes(A[k].T, y[k + 1]) - x.z(rho, k, s)
    inputs = [du, lam_u, lam_rows, nu_b, *x.data] + ([x.lin_g] if s.n_linear else []) + x.cone_inputs()
    return Compiled(f"sqp_expand_{N}_{nx}_{nu}", inputs, [d, ca.vertcat(*y), lam_b], jit=jit)


@lru_cache(maxsize=32)
def _functions(s: QPStructure, jit: bool) -> tuple[Compiled, Compiled]:
    """Both functions of a structure, shared (they hold no problem data; callers take their own buffers)."""
    return compiled_or_inlined(lambda calls: _condense_function(s, calls), jit), _expand_function(s, jit)


class Condensing:
    """The condensed QP of one structure's subproblems, and the sparse solution from the condensed one."""

    def __init__(self, s: QPStructure, jit: bool = False) -> None:
        self.s = s
        N, nx, nu, nv = s.N, s.nx, s.nu, s.nv
        self.nU = N * nu
        self.iz = (np.arange(N + 1)[:, None] * nv + np.arange(nx)).ravel()
        self.iu = (np.arange(N)[:, None] * nv + nx + np.arange(nu)).ravel()
        lb, ub = np.zeros(s.n, bool), np.zeros(s.n, bool)
        lb[list(s.finite_lb)], ub[list(s.finite_ub)] = True, True
        self.lb_u, self.ub_u = lb[self.iu], ub[self.iu]
        self.rows, self.n_fixed = state_rows(s)
        condense, expand = _functions(s, jit)
        self._condense, self._expand = condense.copy(), expand.copy()
        self._views = self._name(self._condense.flat_buffers())

    def _name(self, out: list[np.ndarray]) -> dict:
        """The condensing's outputs by name, as views of its buffers."""
        s, nU, m = self.s, self.nU, len(self.rows)
        c = {"H": out[0].reshape(nU, nU, order="F"), "q": out[1], "xl": out[2], "xu": out[3],
             "G": out[4].reshape(m, nU, order="F"), "gl": out[5], "gu": out[6]}
        o = 7
        if s.n_linear:
            c["lin_G"], c["lin_h"] = out[7].reshape(s.n_linear, nU, order="F"), out[8]
            o = 9
        c["cones"] = [(out[o + 2 * j], out[o + 2 * j + 1].reshape(-1, nU, order="F")) for j in range(len(s.cone_sizes))]
        return c

    def _data(self, data: QPData) -> list:
        """The subproblem's arrays in the functions' input order (C-order ravels, no copies)."""
        return [data.H.ravel(), data.HN.ravel(), data.q, data.A.ravel(), data.B.ravel(), data.b]

    def _cones(self, data: QPData) -> list:
        return [a.ravel() for r, J, JN in zip(data.cone_r, data.cone_J, data.cone_JN) for a in (r, J, JN)]

    def condense(self, data: QPData) -> dict:
        """Dense data of the condensed QP: one dict of views of this object's buffers, the same each call, its
        values valid until the next condense (read them, do not change them).

        H (nU × nU, symmetric, Fortran order), q, input bounds xl/xu, the state rows G (state_rows' order)
        with bounds gl/gu, [lin_G, lin_h: the linear rows], cones: [(r̄, J̄)].
        """
        args = self._data(data) + [data.lb, data.ub]
        if self.s.n_linear:
            args += [data.lin_g.ravel(), data.lin_h]
        self._condense.flat(*args, *self._cones(data))
        return self._views

    def expand(self, data: QPData, du: np.ndarray, lam_u: np.ndarray, lam_rows: np.ndarray,
               nu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(d, y, λ_b) of the sparse QP from the condensed solution (copies: the caller keeps them).

        ``lam_u``: the input-bound multipliers, ``lam_rows`` the state-bound ones (> 0 at the upper
        bound), ``nu`` the objective-bound multipliers (cones first, then linear rows).
        """
        args = [du, lam_u, lam_rows, nu, *self._data(data)]
        if self.s.n_linear:
            args.append(data.lin_g.ravel())
        d, y, lam_b = self._expand.flat(*args, *self._cones(data))
        return d.copy(), y.copy(), lam_b.copy()
