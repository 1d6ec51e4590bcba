"""The SQP subproblem and the solvers that take it: native Clarabel, native PIQP, cvxpy.

One step d = Δw of w = (z_0, u_0, …, z_{N−1}, u_{N−1}, z_N) solves

    min  ½ dᵀ H d + qᵀ d
    s.t. d_{z_0} = b_0,   d_{z_{k+1}} − A_k d_{z_k} − B_k d_{u_k} = b_{k+1}      (multipliers y)
         lb ≤ d ≤ ub                                                         (λ_b = λ⁺ − λ⁻)
         ‖W^{1/2}(r + J_r d)‖² ≤ δ   (cone)   or   J + ∇Jᵀ d ≤ δ   (linear)       (ν)

with H block-diagonal by stage. Every multiplier is that of L = f + yᵀ(…) + λ_bᵀ(…) + ν(…),
the sign convention of the SolveResult. The sparsity pattern is fixed by the problem's
dimensions and its finite bounds (pattern.py): each solver is set up once and then only
receives new values (scattered into the fixed CSC order with precomputed permutations).
One adapter per solver: clarabel.py, piqp.py, cvxpy.py; condensed.py eliminates the states
first (a dense QP in the input steps, PIQP's dense interface or Clarabel).

An adapter keeps state between solves (Clarabel keeps the equilibration of its first data,
cvxpy's OSQP warm-starts), so its answers depend on what it solved before: a backend
keeps its own adapters and resets the native ones at the start of each SQP solve (``reset``;
cvxpy's state is cvxpy's own).
"""

from __future__ import annotations

from solvers.sqp.qp.clarabel import ClarabelQP
from solvers.sqp.qp.condensed import CondensedClarabelQP, CondensedPiqpQP
from solvers.sqp.qp.cvxpy import CvxpyQP
from solvers.sqp.qp.pattern import QPData, QPSolution, QPStructure
from solvers.sqp.qp.piqp import PiqpQP

__all__ = ["CONDENSED_KINDS", "CONE_KINDS", "QP_KINDS", "ClarabelQP", "CondensedClarabelQP", "CondensedPiqpQP",
           "CvxpyQP", "PiqpQP", "QPData", "QPSolution", "QPStructure",
           "make_qp"]

QP_KINDS = ("clarabel", "piqp", "cvxpy-clarabel", "cvxpy-piqp", "cvxpy-osqp")
CONE_KINDS = ("clarabel", "cvxpy-clarabel")  # QP solvers that take a second-order cone
CONDENSED_KINDS = ("clarabel", "piqp")  # QP solvers with a condensed form


def make_qp(kind: str, s: QPStructure, tol: float, max_iter: int, form: str = "sparse", jit: bool = False):
    """The QP solver object for a backend name ("clarabel", "piqp", "cvxpy-<solver>") and form (sparse, condensed).

    ``jit``: the condensing compiled to C (solvers/sqp/qp/condensing.py).
    """
    if form == "condensed":
        if kind not in CONDENSED_KINDS:
            raise ValueError(f"no condensed form for {kind!r}")
        adapter = CondensedClarabelQP if kind == "clarabel" else CondensedPiqpQP
        return adapter(s, tol, max_iter, jit)
    if kind == "clarabel":
        return ClarabelQP(s, tol, max_iter)
    if kind == "piqp":
        return PiqpQP(s, tol, max_iter)
    if kind.startswith("cvxpy-"):
        return CvxpyQP(s, kind.removeprefix("cvxpy-").upper(), tol, max_iter)
    raise ValueError(f"unknown QP solver {kind!r}")
