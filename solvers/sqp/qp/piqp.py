"""The subproblem through PIQP's sparse API: A x = b, h_l ≤ G x ≤ h_u, x_l ≤ x ≤ x_u.

PIQP takes no cones: the objective bounds are linearised rows of G. Set up on the first
solve, then updated in place.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from solvers.sqp.qp.pattern import (
    Pattern, QPData, QPSolution, QPStructure, Timer, dense_block, dynamics_source, dynamics_triplets,
    hessian_triplets,
)


_NAMES: dict = {}


def status_name(status) -> str:
    """PIQP's status as text without the enum's prefix ("PIQP_SOLVED"): str() of a pybind11 enum costs microseconds."""
    name = _NAMES.get(status)
    if name is None:
        name = _NAMES[status] = str(status).removeprefix("Status.")
    return name


def configure(solver, tol: float, max_iter: int):
    """PIQP's settings for the SQP's subproblems (sparse or dense solver): quiet, tol on every residual."""
    st = solver.settings
    st.verbose = False
    st.eps_abs = st.eps_rel = tol
    st.eps_duality_gap_abs = st.eps_duality_gap_rel = tol
    st.max_iter = max_iter
    return solver


class PiqpQP:
    """PIQP's sparse API: A x = b, h_l ≤ G x ≤ h_u, x_l ≤ x ≤ x_u; no cones (objective bounds linearised)."""

    def __init__(self, s: QPStructure, tol: float, max_iter: int) -> None:
        import piqp

        if s.cone_sizes:
            raise ValueError("PIQP takes no cones: linearise the objective bounds")
        self.s, self._piqp = s, piqp
        pr, pc, self._psrc = hessian_triplets(s)
        self._P = Pattern(pr, pc, (s.n, s.n))
        rows, cols, m = dynamics_triplets(s)
        self._A = Pattern(np.concatenate(rows), np.concatenate(cols), (m, s.n))
        self._aidx = dynamics_source(s, s.N * s.nx * s.nv)[self._A.perm]
        self._pidx = self._psrc[self._P.perm]
        self._solver = None
        self.tol, self.max_iter = tol, max_iter

    def _setup(self, data: QPData, Pv: np.ndarray, Av: np.ndarray) -> None:
        s = self.s
        solver = configure(self._piqp.SparseSolver(), self.tol, self.max_iter)
        self._Pm = sp.csc_matrix((Pv, self._P.indices, self._P.indptr), shape=self._P.shape)
        self._Am = sp.csc_matrix((Av, self._A.indices, self._A.indptr), shape=self._A.shape)
        G = None
        if s.n_linear:  # dense rows, zeros kept: the pattern must not depend on the values
            r, c = dense_block(0, 0, s.n_linear, s.n)
            self._Gp = Pattern(r, c, (s.n_linear, s.n))
            G = self._Gp.matrix(data.lin_g.ravel())
        hl = np.full(s.n_linear, -np.inf) if s.n_linear else None
        solver.setup(self._Pm, data.q, self._Am, data.b, G, hl, data.lin_h if s.n_linear else None,
                     data.lb, data.ub)
        self._G = G
        self._solver = solver

    def _update(self, data: QPData, Pv: np.ndarray, Av: np.ndarray) -> None:
        self._Pm.data[:] = Pv
        self._Am.data[:] = Av
        kw = {}
        if self.s.n_linear:
            self._G.data[:] = data.lin_g.ravel()[self._Gp.perm]
            kw = {"G": self._G, "h_u": data.lin_h}
        self._solver.update(P=self._Pm, c=data.q, A=self._Am, b=data.b, x_l=data.lb, x_u=data.ub, **kw)

    def reset(self) -> None:
        """Forget the solver set up so far: the next solve sets it up afresh."""
        self._solver = None

    def solve(self, data: QPData) -> QPSolution:
        s, clock = self.s, Timer()
        Pv = np.concatenate([data.H.ravel(), data.HN.ravel()])[self._pidx]
        Av = np.concatenate([-data.A.ravel(), -data.B.ravel(), [1.0]])[self._aidx]
        inside = Timer()
        if self._solver is None:
            self._setup(data, Pv, Av)
        else:
            self._update(data, Pv, Av)
        status = self._solver.solve()
        solver_s = inside()
        r = self._solver.result
        ok = status == self._piqp.PIQP_SOLVED
        nus = np.asarray(r.z_u) - np.asarray(r.z_l) if s.n_linear else np.array([])
        return QPSolution(status_name(status), ok, np.array(r.x), np.array(r.y),
                          np.asarray(r.z_bu) - np.asarray(r.z_bl), nus, int(r.info.iter), clock(), solver_s=solver_s)
