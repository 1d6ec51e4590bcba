"""C/GMRES (Ohtsuka): one continuation update per closed-loop step, one compiled call.

The update (the sweeps, the forward-difference products, all k GMRES iterations, the Givens
least-squares solve, the fraction-to-boundary rule and the evaluation at the new inputs) is
one CasADi function, built in solvers.pmp.cgmres_step from the OCP contract and compiled to C
with ``jit`` (the library is cached on disk by the function's hash, solvers.compiled). Python
copies the inputs into its buffers, calls it once and reads the outputs back, the solver's
checks of the data and of the step among them: a step costs k + 2 sweeps and nothing per
iteration.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from problems.ocp import OCP
from solvers.compiled import Compiled, per_ocp
from solvers.pmp.bounds import FRACTION_TO_BOUNDARY
from solvers.pmp import cgmres_step


class Update(NamedTuple):  # not a frozen dataclass: built on every step, in a tenth of the time
    """The outcome of one update, at the new inputs U⁺ (U, F, Z, Λ, lam_u as (rows, stages)), and its checks."""

    U: np.ndarray  # (nu, N)
    F: np.ndarray  # (nu, N): H_ω (17e) at U
    Phi: float  # the barrier objective Φ
    Z: np.ndarray  # (nx, N+1)
    Lam: np.ndarray  # (nx, N+1): the costates λ_0 … λ_N
    J: np.ndarray  # (n_obj,)
    gmres_residual: float  # ‖b − F_U ΔU‖ that GMRES reached
    stationarity: float  # ‖F‖∞
    lam_u: np.ndarray  # (nu, N): γ/(ubu − u) − γ/(u − lbu), InputBounds.bound_multipliers to the digit
    data_finite: bool  # x̂, P, c and the guess finite
    guess_inside: bool  # the guess strictly inside the input bounds (InputBounds.strictly_inside)
    finite: bool  # F, Φ and Z finite
    inside: bool  # U strictly inside the input bounds
    states_inside: bool  # Z strictly inside the state bounds' inequalities (StateBounds.inside)


class Continuation:
    """The compiled C/GMRES(k) update of one OCP; holds no reference to the OCP (cached per OCP)."""

    def __init__(self, ocp: OCP, krylov_dim: int, jit: bool) -> None:
        fun = cgmres_step.continuation_update(ocp, krylov_dim, FRACTION_TO_BOUNDARY)
        ins = fun.mx_in()
        self._call = Compiled("pmp_cgmres_step", ins, fun.call(ins), jit=jit)
        self.compiled = self._call.compiled  # False: no C compiler, CasADi's virtual machine runs it
        self.krylov_dim = krylov_dim
        self._sizes = (ocp.nu, ocp.nx)
        self._mu0 = np.zeros((ocp.nx, ocp.N))

    def __call__(self, U: np.ndarray, x0: np.ndarray, P: np.ndarray, c: np.ndarray, F_prev: np.ndarray,
                 D: np.ndarray, gamma: float, zeta_dt: float, h: float, mu: np.ndarray | None = None,
                 rho_x: float = 1.0) -> Update:
        """One update from the shifted guess U (nu, N) with the data (x̂, P (np × N+1), c).

        Arrays, read column-major. F_prev: the previous update's residual (any shape: stage by stage);
        D: the model curvature of the preconditioner, the same layout; ζΔt, h as in the options;
        μ (nx × N), ρ_x: the state equalities' multipliers and penalty (solvers.pmp.states), μ = 0 by default.
        The guess is used as given: where ``guess_inside`` is false, push it inside and call again.
        """
        mu = self._mu0 if mu is None else mu
        # Flat inputs take Compiled's fast path; the ravels are views where the arrays are column-major (U and P
        # as the solver passes them, F_prev as returned below).
        u, P, F_prev, mu = U.ravel(order="F"), P.ravel(order="F"), F_prev.ravel(order="F"), mu.ravel(order="F")
        # in the order of cgmres_step.OUTPUTS
        u, F, Phi, Z, Lam, J, res, stat, lam_u, checks = self._call.flat(
            u, x0, P, c, F_prev, D, np.array((gamma, zeta_dt, h, rho_x)), mu)
        nu, nx = self._sizes  # the buffers are the function's own: each kept output is copied out of them
        return Update(u.reshape(nu, -1, order="F").copy(), F.copy().reshape(nu, -1, order="F"), float(Phi[0]),
                      Z.reshape(nx, -1, order="F").copy(), Lam.reshape(nx, -1, order="F").copy(), J.copy(),
                      float(res[0]), float(stat[0]), lam_u.reshape(nu, -1, order="F").copy(),
                      *(checks == 1.0).tolist())  # cgmres_step.CHECKS


def krylov_dimension(option: int, n: int) -> int:
    """The Krylov dimension k for n = N·nu unknowns: ``option``, or for 0 ⌈n/8⌉ kept in [15, 20]; at most n.

    Measured on paper-ws, 100-step closed loops, ζΔt = 1 (the drift bound 1e-2·max(1, ‖∇f‖∞) is ~6e3):
    N = 10 (n = 40): k = 15 tracks IPOPT within 3.2e-2, k = 10 within 8.6e-2. N = 40 (n = 160): k = 15
    drifted 15-28 times; k = 20 never (‖H_ω‖∞ median 10-12, max 3e2-5e2); k = 30, 40 at most once but with
    maxima of 5e3 … 1e4; k ≥ 60 drifted on every other step, k = n as well. N = 80 (n = 320): k = 20
    never (median 42, max 5.9e2), k = 40 never but median 4e2, max 8.2e3. A more exact step is worse,
    likely because the undamped step resolves the weakly determined directions (the diagonal
    preconditioner leaves a spectrum of ~1e-3 … 2e2 at N = 40) from forward differences, which a
    small k leaves alone; clipping the whole step instead of each component drifted more.
    ζΔt = 0.5 (k = 40, N = 40) drifted 7 times: the default ζΔt = 1 stays.
    """
    return min(n, option if option > 0 else min(20, max(15, -(-n // 8))))


def continuation(ocp: OCP, krylov_dim: int, jit: bool) -> Continuation:
    """The compiled update of this OCP for the option ``krylov_dim`` (see krylov_dimension), built once per OCP."""

    def build() -> Continuation:  # one per k: options that give the same k share it
        k = krylov_dimension(krylov_dim, ocp.N * ocp.nu)
        return per_ocp(ocp, ("pmp-cgmres-step", k, jit), lambda: Continuation(ocp, k, jit))

    # Kept per option too: k needs ocp.nu, a CasADi query (~20 µs), and a second lookup would cost ~1 µs, per step.
    return per_ocp(ocp, ("pmp-cgmres-option", krylov_dim, jit), build)
