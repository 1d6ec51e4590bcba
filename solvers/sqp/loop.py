"""One SQP solve: the start, the evaluation and termination tests, the subproblem, the step.

Each iteration evaluates the model at w (one call), tests termination on the scaled KKT
residual (kkt.py), assembles the QP (convexify.py; in the condensed form, first the blocks as they are,
convexified only where the reduced Hessian is not positive definite) and solves it, finds the step length
(globalization.py; full step in RTI) and moves w and the multipliers. With a cone for
J_j ≤ δ_j and the exact Hessian, the linearised bound takes over once the KKT residual
is below ``cone_switch`` after a full step, or when the cone QP fails (numerically or infeasible). A subproblem
that fails (no feasible point, or the solver's numerical failure) is solved in its elastic form
(solvers/sqp/qp/elastic.py) until the elastic slacks vanish; elastic steps leave the multipliers, and so
do steps whose multipliers dwarf the elastic penalty (MULTIPLIER_LIMIT). An objective bound that the QP
found inactive in its linearisation, but that binds through its curvature after the step, keeps its
multiplier (BOUND_HOLD).
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from problems.ocp import Guess
from solvers.sqp.convexify import ACTIVE_RHO, active_curvature, curvature_weights, exact_qp_hessian, without_cones
from solvers.sqp.globalization import TINY_STEP, Filter, l1_line_search, violation
from solvers.sqp.kkt import kkt_residual, multiplier_weights, objective_scaling
from solvers.sqp.model import Evaluation, SolveData
from solvers.sqp.qp import QPData, QPSolution
from solvers.sqp.qp.elastic import solve_elastic

if TYPE_CHECKING:
    from solvers.sqp import SQPOptions


ELASTIC_MU = 100.0  # the elastic penalty μ relative to max(1, ‖∇f‖∞)
ELASTIC_SLACK = 1e-9  # linearised infeasibility Σ slacks below which the next subproblem is the plain QP
# RTI: a step whose new iterate has a dynamics defect above this (in the states' own units: m, rad, m/s,
# rad/s) has its states replaced by the rollout of its inputs from x̂. One full Gauss-Newton step from far
# off the path predicts states the linearisation cannot reach; shifted and linearised again, the defects
# grew 18 → 70 → 6e6 → 2e227 in four steps, after which every QP failed (measured on a 5 m offset start:
# 196 of 200 steps, and the same with acados' RTI). The rollout keeps the step's inputs and makes the plan
# consistent. A defect of 1 is far above what RTI leaves on the paper's scenarios, so there RTI is unchanged.
RTI_MAX_DEFECT = 1.0
# A QP whose multipliers exceed this many times the elastic penalty μ has a nearly degenerate linearisation: its
# step is taken, its multipliers are not, as for an elastic step. Taken into the next Hessian they wreck it
# (measured: authors-lo-section5's cold LO stage 1, a terminal set beside active bounds: |λ| 5e11 after the
# third iteration's QP, then the Hessian's diagonal at 1e22 and every QP at PIQP's iteration limit). Solving
# such QPs in their elastic form instead cost offset:waypoints' LO stage 2 IPOPT's minimum (4.5e-2 above it,
# where its plain QPs with |λ| 1e11 reach it).
MULTIPLIER_LIMIT = 1e3
# A QP multiplier below this share of the iterate's ν_j says the QP found the linearised bound J_j ≤ δ_j inactive.
# Where the step then leaves J_j above δ_j, or nearer to it than the linearisation's error on J_j, ν_j is kept
# (BOUND_HOLD in Iteration._take_step): LO stage 2 starts at the J_1-optimum, where ∇J_1 ≈ 0 and the
# linearised bound says nothing, and the bound's curvature, not its gradient, decides whether it binds.
BOUND_HOLD = 1e-2
# An elastic step whose line search fails, where the elastic QP predicts less than this share of the violation θ
# away, ends the solve as locally infeasible: the linearisation cannot reduce θ and no step along it does, so w is
# (to first order) a stationary point of the violation. Measured on the terminal-set scenarios started 2 m off the
# path (IPOPT: Infeasible_Problem_Detected on paper-lo-terminal, Maximum_Iterations_Exceeded on
# authors-lo-section5): the predicted violation settles within 0.3 % of θ ≈ 1.6, which no step reduces.
INFEASIBLE_SHARE = 1e-2


def clip(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """np.clip's result (NaN kept) without its dispatch, a few µs per call on every iteration."""
    return np.minimum(np.maximum(x, lo), hi)


def _multipliers(a: np.ndarray | None, shape: tuple) -> np.ndarray:
    if a is None or np.shape(a) != shape or not np.isfinite(a).all():
        return np.zeros(shape)
    return np.array(a, dtype=float)


class Iteration:
    """The state of one solve (iterate, multipliers, filter, counters, timers) and its steps."""

    def __init__(self, options: "SQPOptions", exact: bool, data: SolveData, qp, qp_local, cones: tuple,
                 guess: Guess, capture: list | None, trace: list, qp_kind: str = "clarabel") -> None:
        self.o, self.exact, self.data = options, exact, data
        self.qp, self.qp_local, self.cones = qp, qp_local, cones
        self.capture, self.trace = capture, trace
        self.rti = options.mode == "rti"
        self.mu = 0.0  # ℓ1 penalty
        self.history: list[tuple[float, float]] = []
        self.status, self.success, self.it, self.kkt = "max_iter", False, 0, np.inf
        self.ev: Evaluation | None = None
        self.J: np.ndarray | None = None  # the objectives at the returned iterate where ev was not evaluated there (RTI)
        self.alpha, self.n_modified, self.n_acceptable = 0.0, 0, 0
        self.filter = Filter()
        self.use_cone = bool(cones)
        self.qp_kind = qp_kind
        self.elastic, self.elastic_mu, self.elastic_slack, self.n_elastic = False, 0.0, 0.0, 0
        self.n_proximal = 0
        self.n_rollout = 0
        self.refreshed = False  # the multipliers were refreshed at this iterate (_refresh_multipliers)
        self.reduced = None  # (H, H_N, q): this iteration's QP is the condensed one of these blocks (_solve_reduced)
        self.solved = None  # otherwise the data of the (sparse or condensed) QP this iteration's step solves
        self.mirrored = False  # that QP has every block mirrored: the retry after the Riccati-transformed one failed
        self.active_pen = None
        self.t_eval = self.t_qp = self.t_qp_solver = self.t_conv = 0.0
        self.deadline = time.perf_counter() + options.time_limit if options.time_limit > 0 else np.inf
        self._start(guess)

    def _start(self, guess: Guess) -> None:
        """The guess with z_0 = x̂, projected onto the (linear) bounds so every step stays inside."""
        model, N, nx = self.data.model, self.data.model.N, self.data.model.nx
        w = np.empty(model.n)
        w[model.iz], w[model.iu] = guess.Z, guess.U
        w[model.iz[0]] = self.data.x0
        self.w = clip(w, model.lbw, model.ubw)
        self.lam = _multipliers(guess.lam_dyn, (N + 1, nx))
        self.lam_b = np.zeros(model.n)
        if guess.lam_u is not None and guess.lam_u.shape == model.iu.shape:
            self.lam_b[model.iu] = guess.lam_u
        if guess.lam_z is not None and guess.lam_z.shape == model.iz.shape:
            self.lam_b[model.iz[1:]] = guess.lam_z[1:]
        self.nu = np.zeros(len(self.data.bounded))
        if guess.nu is not None and len(guess.nu) == len(self.data.bounded):
            self.nu = np.maximum(np.asarray(guess.nu, float), 0.0)

    def run(self) -> None:
        """Iterate until a termination test or a failure sets the status."""
        while True:
            if self._evaluate() or self._terminated():
                return
            solved = self._solve_subproblem()
            if solved is None:  # the cone gave way to the linearised bound: the same iterate again
                continue
            sol, Ps = solved
            self.it += 1
            if not sol.success:
                # As IPOPT ends where it cannot go on from an acceptable point: the iterate stands.
                acceptable = self.kkt <= self.o.acceptable_tol and not self.rti
                self.status, self.success = ("acceptable", True) if acceptable else (f"qp_failed: {sol.status}", False)
                return
            step = self._step_length(sol, Ps)
            if step is None:
                if self._refresh_multipliers(sol, Ps):
                    continue
                return
            self._take_step(*step, Ps)
            if self.rti:
                self._finish_rti()
                return

    # -- evaluation and termination -----------------------------------------------------
    def _evaluate(self) -> bool:
        """Values, derivatives and Hessian blocks at w, and the KKT residual; True on a failed evaluation."""
        data = self.data
        t0 = time.perf_counter()
        cw = multiplier_weights(data.c, data.bounded, self.nu)
        self.se, self.sg = curvature_weights(self.exact, cw, self.nu, data.bounded, self.cones)
        ev = self.ev = data.model.evaluate(self.w, data.x0, data.P, self.lam, self.se, self.sg, self.lam_b, cw)
        self.t_eval += time.perf_counter() - t0
        if not ev.finite:
            self.status = "evaluation_failed: non-finite function or derivative"
            return True
        if self.it == 0:
            # IPOPT's gradient-based objective scaling at the start, so that tol means the same.
            self.scale = objective_scaling(ev, data.c, data.bounded)
        self.kkt = kkt_residual(data, ev, self.nu, self.scale)
        self.trace.append((self.kkt, self.alpha))
        if self.use_cone and self.exact and self.alpha == 1.0 and self.kkt <= self.o.cone_switch:
            self.use_cone = False
        return False

    def _terminated(self) -> bool:
        """The termination tests at the evaluated iterate (RTI: after its one step only)."""
        o = self.o
        if self.kkt <= o.tol and not self.rti:
            self.status, self.success = "converged", True
            return True
        self.n_acceptable = self.n_acceptable + 1 if self.kkt <= o.acceptable_tol else 0
        if o.acceptable_iter and self.n_acceptable >= o.acceptable_iter and not self.rti:
            self.status, self.success = "acceptable", True
            return True
        if not self.rti and time.perf_counter() > self.deadline:
            self.status = "timeout"
            return True
        return self.it >= (1 if self.rti else o.max_iter)

    # -- the subproblem -------------------------------------------------------------------
    def _assemble(self, b: np.ndarray, mirror: bool = False, linear: bool = False) -> tuple[QPData, np.ndarray | None, int]:
        """The QP at w with equality right-hand side b: (data, Riccati P_k or None, convexified stages).

        ``linear``: the objective bounds as linearised rows even where the cone is in use (elastic mode).
        """
        ev, o = self.ev, self.o
        if self.exact:
            H, HN, qt, Ps, n_mod, pen = exact_qp_hessian(ev, b, self.q, self.nu, self.cones if self.use_cone else (),
                                                         o.convexify, o.min_eig, mirror, ev.active, ev.centre,
                                                         self.data.model.riccati)
            self.active_pen = (pen, ev.centre)
        else:
            H, HN, qt, Ps, n_mod = ev.H, ev.HN, self.q, None, 0
            self.active_pen = None
        return self._qp_data(H, HN, qt, b, linear), Ps, n_mod

    def _qp_data(self, H: np.ndarray, HN: np.ndarray, q: np.ndarray, b: np.ndarray, linear: bool = False) -> QPData:
        """The QP at w with these blocks, gradient and equality right-hand side: bounds, cones or linearised rows."""
        ev, model, data = self.ev, self.data.model, self.data
        qp_data = QPData(H=H, HN=HN, q=q, A=ev.A, B=ev.B, b=b.ravel(), lb=model.lbw - self.w, ub=model.ubw - self.w)
        if self.use_cone and not linear:
            qp_data.cone_r, qp_data.cone_J, qp_data.cone_JN = ev.cone_r, ev.cone_J, ev.cone_JN
            qp_data.cone_t = [float(np.sqrt(max(d, 0.0))) for d in data.delta]
        elif data.bounded:
            qp_data.lin_g, qp_data.lin_h = ev.G[list(data.bounded)], data.delta - ev.J[list(data.bounded)]
        return qp_data

    def _solve_reduced(self, qp) -> QPSolution | None:
        """The condensed QP of the exact Hessian's blocks without the Riccati recursion, where its Hessian (the reduced
        Hessian) is positive definite and the QP is solved; None otherwise (the blocks are then convexified as before).

        The blocks carry the active bounds' curvature of the recursion's first attempt (convexify.exact_qp_hessian:
        ρ = ACTIVE_RHO[0] × the largest diagonal entry, on the bounds held active at w), so that this is the QP
        the recursion would convexify: the recursion leaves a QP unchanged on its feasible set wherever it
        succeeds, so the condensed QP is the same up to rounding, and the recursion and the multipliers'
        correction by −P_k d_z,k are not needed. (Without that curvature the QP differs where its solution leaves
        an active bound: authors-lo's cold LO stage 2 took 10 iterations instead of 6.) With a cone, the blocks
        less the curvature the cone carries (convexify.without_cones, the recursion's first candidate). Not in the
        elastic phase.
        """
        ev = self.ev
        # As the recursion's candidates: with a cone, first the blocks less its curvature, then the whole Hessian.
        candidates = [without_cones(ev, self.nu), (ev.H, ev.HN)] if self.use_cone else [(ev.H, ev.HN)]
        active = ev.active is not None and bool(ev.active.any())
        rho = ACTIVE_RHO[0] * ev.hdiag
        for i, (H, HN) in enumerate(candidates):
            t0 = time.perf_counter()
            q = self.q
            if active:
                H, HN, q = active_curvature(H, HN, self.q, ev.active, ev.centre, rho)
            qp_data = self._qp_data(H, HN, q, -ev.g)
            self.t_conv += time.perf_counter() - t0
            sol = qp.solve_if_convex(qp_data, self.o.min_eig)
            if sol is not None:
                break
        else:
            return None
        self._count(sol)
        if self.capture is not None:
            self.capture.append((qp.s, qp_data, sol))
        if not sol.success:
            return None
        self.n_modified += i
        self.reduced = (H, HN, q)
        self.active_pen = (np.where(ev.active, rho, 0.0), ev.centre) if active else None
        return sol

    def _solve_subproblem(self) -> tuple[QPSolution, np.ndarray | None] | None:
        """(QP solution, Riccati P_k or None); None where the cone QP failed and the linearised bound takes over."""
        self.q = self.data.c @ self.ev.G
        qp = self.qp_now = self.qp if self.use_cone or not self.cones else self.qp_local
        self.reduced = self.solved = None
        self.mirrored = False
        if self.exact and not self.elastic and hasattr(qp, "solve_if_convex"):
            sol = self._solve_reduced(qp)
            if sol is not None:
                return sol, None
        t0 = time.perf_counter()
        qp_data, Ps, n_mod = self._assemble(-self.ev.g)
        self.n_modified += n_mod
        self.t_conv += time.perf_counter() - t0
        if self.elastic:  # the last subproblem was infeasible: elastic until its slacks vanish
            elastic = self._solve_elastic()
            if elastic is not None:
                return elastic, None
        sol = qp.solve(qp_data)
        if self.capture is not None:  # for cross-checks of the QP layer
            self.capture.append((qp.s, qp_data, sol))
        self._count(sol)
        if not sol.success and self.use_cone and self.exact:
            # The cone subproblem ran into numerical trouble, or the Gauss-Newton model of J_j ≤ δ_j cannot be met
            # within the linearised dynamics: go on with the linearised bound, elastic only if that fails too.
            # A cold LO stage 2 (J_1 − δ ~ 1.8e5 at the start) went elastic on every iteration of the cone instead,
            # its steps cut to α ~ 0.03-0.25, to max_iter at KKT ~30 (paper-lo's solve study: all 9 states, from
            # the cold start; linearised: converged in 29-32 iterations, as PIQP).
            self.use_cone = False
            return None
        if not sol.success and self.exact and Ps is not None:
            # The Riccati-transformed blocks can be badly scaled (a large ν): retry with mirrored blocks. An
            # "infeasible" too: at paper-lo's LO stage-2 solution (ν ~ 1e5) their eigenvalues span 1e-8 to 7e10,
            # and PIQP through cvxpy called such a QP infeasible that native PIQP solves in 14 iterations.
            qp_data, Ps, _ = self._assemble(-self.ev.g, mirror=True)
            self.mirrored = True
            sol = qp.solve(qp_data)
            self._count(sol)
        if not sol.success:
            # No feasible point of the linearisation (or the solver could not find one): the elastic QP
            # (in RTI too: its one step then minimises the linearised violation, rather than none at all).
            elastic = self._solve_elastic()
            if elastic is not None:
                return elastic, None
        self.solved = qp_data
        return sol, Ps

    def _count(self, sol: QPSolution) -> None:
        """A solved QP's times: the adapter's whole solve, and inside the QP solver."""
        self.t_qp += sol.time_s
        self.t_qp_solver += sol.solver_s

    def _elastic_penalty(self) -> float:
        """ELASTIC_MU · max(1, ‖∇f‖∞): the elastic penalty μ at w."""
        return ELASTIC_MU * max(1.0, float(abs(self.q).max()))

    def _multipliers_unusable(self, sol: QPSolution) -> bool:
        """An elastic QP's (the penalty's), or multipliers above MULTIPLIER_LIMIT times the elastic penalty."""
        if sol.loose_rows is not None:
            return True
        big = abs(np.concatenate((sol.y, sol.lam_b, sol.nu))).max()  # NaN: unusable
        return not big <= MULTIPLIER_LIMIT * self._elastic_penalty()

    def _solve_elastic(self) -> QPSolution | None:
        """The Sℓ1QP (solvers/sqp/qp/elastic.py) at w with mirrored blocks; sets self.elastic, None where it fails.

        μ = max(previous μ, ELASTIC_MU · max(1, ‖∇f‖∞)), never decreased within a solve.
        """
        data = self.data
        qp_data, _, _ = self._assemble(-self.ev.g, mirror=True, linear=True)
        self.elastic_mu = max(self.elastic_mu, self._elastic_penalty())
        s = replace(self.qp_now.s, cone_sizes=(), n_linear=len(data.bounded))
        tol = self.o.qp_tol or max(1e-10, min(1e-9, 0.1 * self.o.tol))
        sol, slack = solve_elastic(self.qp_kind, s, qp_data, self.elastic_mu, self.scale[1], tol,
                                   max(self.o.qp_max_iter, 500))
        self._count(sol)
        if self.capture is not None:
            self.capture.append((s, qp_data, sol))
        self.n_elastic += 1
        if not sol.success:
            self.elastic = False
            return None
        self.elastic = slack > ELASTIC_SLACK
        self.elastic_slack = slack
        return sol

    def _correction(self, g_trial: np.ndarray, bound_error: np.ndarray) -> QPSolution | None:
        """Second-order correction: the QP again with the defects at w + d subtracted, and on the linearised
        objective bounds their linearisation's error J_j(w + d) − J_j − ∇J_jᵀd (``bound_error``).

        The bounds' part: at an active J_1 ≤ δ with ν ~ 8e4 (sqp-clarabel's local phase, LO stage 2), steps of
        |d| ~ 2.5e-8 raised J_1 above δ by its curvature (θ from rounding to 10× rounding, φ at rounding), the
        filter cut them to α ~ 1e-5 … 1e-6 and the KKT residual stayed at 7e-6 … 2.5e-4 to max_iter (line-lo
        step 88 of 100, paper-lo steps 76 and 176 of 200). This correction, or the filter's tolerance for the
        bound's rounding (Filter.search), each alone, ends line-lo's step 88 converged; both are kept, as IPOPT's
        correction covers every constraint. Where ∇J_j ≈ 0 the corrected bound may have no feasible step: that
        QP fails, and the step is searched without a correction.

        None after the mirrored retry (the Riccati-transformed QP failed): the correction re-solves the step's
        model, and mirrored blocks are a model of |∇²L|, not of the problem's curvature. Measured on
        authors-lo-section5 at N = 20 with sqp-piqp (the loop here whose steps come from that retry most often:
        46 corrections of mirrored steps in 60 steps), 60 and 100 closed-loop steps, failed (SQP iterations):
        with the mirrored QP corrected 4 (2103) and 10 (3755), without a correction 2 (2059) and 5 (3705).
        Before, the correction re-assembled the Riccati-transformed QP, whose multipliers were then taken
        without its P_k: 3 (2361) and 6 (4079). authors-lo-section5 at N = 10 and paper-lo-terminal at N = 20:
        the same failures, iterations within 2 %; the hashed loops of the paper's scenarios bit-identical.
        """
        if self.mirrored:
            return None
        if self.reduced is not None:
            qp_data = self._qp_data(*self.reduced, -self.ev.g - g_trial)
        else:
            qp_data, _, _ = self._assemble(-self.ev.g - g_trial)  # same H, so the same P_k
        if qp_data.lin_h is not None:  # the cone is J_j's own (Gauss-Newton) model: no linearisation to correct
            qp_data.lin_h = qp_data.lin_h - bound_error
        sol = self.qp_now.solve_if_convex(qp_data, None) if self.reduced is not None else self.qp_now.solve(qp_data)
        self._count(sol)
        return sol if sol.success else None

    def _proximal(self) -> QPSolution | None:
        """The QP at w again with σ = ``proximal`` · max|diag H| added to its Hessian's diagonal, for a line search
        that found no step above globalization.PROXIMAL_ALPHA (Filter.search): its step leaves alone the directions
        the Hessian hardly curves, along which the QP's step was long and the trials rose in θ and φ.

        Measured at authors-lo-section5, N = 20: the reduced Hessian has 10 eigenvalues of 2e-11 … 1e-10 (surge
        forces alternating between stages) beside a largest diagonal entry of 2e5; gradients of 5e-9 along them gave
        QP steps of ~90, the second-order correction re-solved the same QP, and the filter cut α to 1e-5 … 1e-11
        until max_iter. 60 closed-loop steps, failed (SQP iterations), without → with it (σ = 1e-8 relative):
        sqp-piqp 5 (2456) → 3 (2361), sqp-clarabel 8 (2601) → 4 (2495); σ = 1e-12, 1e-10, 1e-6 relative: 1 and 7,
        2 and 10, 4 and 5 failed. The same failures on paper-lo (N = 10, 40), authors-lo, line-lo (also 2 m off the
        path), paper-lo-terminal and authors-lo-section5 at N = 10, iterations within 5 %; the cold solves of
        tests/test_sqp_robust.py are bit-identical. A σ in every QP instead (1e-8) made the terminal-set loops
        40-75 % slower and failed paper-lo-terminal steps.
        """
        self.n_proximal += 1
        sigma = self.o.proximal * self.ev.hdiag
        if self.reduced is not None:
            H, HN, q = self.reduced
            qp_data = self._qp_data(H + sigma * np.eye(H.shape[-1]), HN + sigma * np.eye(HN.shape[-1]), q, -self.ev.g)
            sol = self.qp_now.solve_if_convex(qp_data, None)
        else:  # the QP the step solved (Riccati-transformed or mirrored: its P_k stand for this one's multipliers)
            qp = self.solved
            qp_data = replace(qp, H=qp.H + sigma * np.eye(qp.H.shape[-1]), HN=qp.HN + sigma * np.eye(qp.HN.shape[-1]))
            sol = self.qp_now.solve(qp_data)
        self._count(sol)
        return sol if sol.success else None

    # -- the step -------------------------------------------------------------------------
    def _multipliers_of(self, sol: QPSolution, Ps: np.ndarray | None) -> np.ndarray:
        """The equality multipliers y of the unmodified QP (the Riccati transformation shifts them by −P_k d_z,k).

        Without a cone, of y − P_k d_z,k and the multipliers that solve the unmodified QP's state rows exactly
        (_state_row_multipliers), the one whose stationarity residual on every row is the smaller. Near the
        fixed terminal states P_k reaches ~2e5 (the active bounds' curvature), and the shift multiplies the QP
        solver's error on the equality rows by it: at authors-lo-section5, N = 20, sqp-clarabel's KKT residual
        stalled at 1.4e-6 … 4.8e-6, its largest entry always the stationarity of the same state row, two stages
        before the terminal set. 60 closed-loop steps, failed (SQP iterations), before → after: sqp-clarabel 14 (3335) → 8 (2601),
        sqp-piqp 6 (2516) → 5 (2456); the state-row multipliers alone: 5 and 9. paper-lo-terminal, authors-lo-
        section5 at N = 10 and paper-lo at N = 10 and 40: the same failures, iterations within 2 %.
        """
        model = self.data.model
        y = sol.y.reshape(model.N + 1, model.nx)
        if Ps is not None:
            # The moved terms ½ d_z,kᵀ P_k d_z,k have gradient −P_k d_z,k on the rows of z_k (k = 0 … N):
            # Jcᵀ μ with μ_k = −P_k d_z,k, so the unmodified QP's multipliers are y − P_k d_z,k.
            y = y - np.einsum("kij,kj->ki", Ps, sol.d[model.iz])
            if not self.use_cone:
                rho = self._qp_gradient(sol)
                y_rows = self._state_row_multipliers(rho)
                if self._stationarity(rho, y_rows) < self._stationarity(rho, y):
                    y = y_rows
        return y

    def _qp_gradient(self, sol: QPSolution) -> np.ndarray:
        """ρ = H d + q + λ_b + Σ_j ν_j ∇J_j: the unmodified QP's Lagrangian gradient at its solution, less the
        dynamics rows' Jcᵀ y (H the blocks before convexification, λ_b as _bound_multipliers_of)."""
        model, ev = self.data.model, self.ev
        nv, N = model.nv, model.N
        rho = self.q + self._bound_multipliers_of(sol)
        rho[: N * nv] += np.einsum("kij,kj->ki", ev.H, sol.d[: N * nv].reshape(N, nv)).ravel()
        rho[N * nv :] += ev.HN @ sol.d[N * nv :]
        if len(self.data.bounded) and len(sol.nu):
            rho += ev.G[list(self.data.bounded)].T @ sol.nu
        return rho

    def _state_row_multipliers(self, rho: np.ndarray) -> np.ndarray:
        """y with the state rows of ρ + Jcᵀ y = 0 exact, backwards: y_N = −ρ_{z_N}, y_k = A_kᵀ y_{k+1} − ρ_{z_k}."""
        model, A = self.data.model, self.ev.A
        y = np.empty((model.N + 1, model.nx))
        y[model.N] = -rho[model.iz[model.N]]
        for k in range(model.N - 1, -1, -1):
            y[k] = A[k].T @ y[k + 1] - rho[model.iz[k]]
        return y

    def _stationarity(self, rho: np.ndarray, y: np.ndarray) -> float:
        """‖ρ + Jcᵀ y‖∞ (z_0 = x̂: +y_0; z_{k+1} − F_k: +y_{k+1}, −A_kᵀ y_{k+1}, −B_kᵀ y_{k+1})."""
        model, ev = self.data.model, self.ev
        r = rho.copy()
        r[model.iz] += y
        r[model.iz[:-1]] -= np.einsum("kji,kj->ki", ev.A, y[1:])
        r[model.iu] -= np.einsum("kji,kj->ki", ev.B, y[1:])
        return float(abs(r).max())

    def _bound_multipliers_of(self, sol: QPSolution) -> np.ndarray:
        """The bound multipliers of the unmodified QP: λ_b + ρ_j (d_j − c_j) on the active bounds' curvature.

        Zero change where the QP kept those bounds active; where it left one, the multiplier has the
        sign that says so (and the next iteration no longer treats the bound as active).
        """
        if self.active_pen is None:
            return sol.lam_b
        pen, centre = self.active_pen
        return sol.lam_b + pen * (sol.d - centre)

    def _step_length(self, sol: QPSolution, Ps: np.ndarray | None) -> tuple[float, QPSolution, np.ndarray | None] | None:
        """(α, the QP solution stepped along: the correction's if taken, J at the new iterate where the line search
        evaluated it); None where the line search failed."""
        if self.rti:
            return 1.0, sol, None
        elastic = sol.status.startswith("elastic")
        if elastic and self.elastic and abs(sol.d).max() <= TINY_STEP * (1.0 + abs(self.w).max()):
            self.status = f"locally_infeasible: elastic step vanishes at linearised violation {self.elastic_slack:.1e}"
            return None
        t0 = time.perf_counter()
        if self.o.globalization == "filter":
            alpha, sol, J_new = self.filter.search(self.data, self.w, sol, self.ev, self.q, self.scale, self.nu,
                                                   None if elastic else self._correction,
                                                   None if elastic or not self.o.proximal else self._proximal)
        else:
            y = self._multipliers_of(sol, Ps)
            self.mu = max(self.mu, 1.1 * max(np.max(np.abs(y), initial=0.0), np.max(sol.nu, initial=0.0)) + 1e-8)
            alpha, self.history, J_new = l1_line_search(self.data, self.w, sol.d, self.ev, self.q, self.mu,
                                                        self.history)
        self.t_eval += time.perf_counter() - t0
        if alpha is None and abs(sol.d).max() <= TINY_STEP * (1.0 + abs(self.w).max()):
            alpha = 1.0  # a step at rounding level: merit values cannot tell it apart (IPOPT: tiny step)
        if alpha is None:
            acceptable = self.kkt <= self.o.acceptable_tol
            self.status, self.success = ("acceptable", True) if acceptable else ("line_search_failed", False)
            if elastic and not acceptable:
                theta = violation(self.ev.J, self.ev.g, self.data.bounded, self.data.delta, self.scale[1])
                if self.elastic_slack >= (1.0 - INFEASIBLE_SHARE) * theta:
                    self.status = (f"locally_infeasible: violation {theta:.2e}, the elastic QP's prediction "
                                   f"{self.elastic_slack:.2e}, and no step reduces it")
            return None
        return alpha, sol, J_new

    def _refresh_multipliers(self, sol: QPSolution, Ps: np.ndarray | None) -> bool:
        """After a failed line search, once per iterate: the QP's multipliers replace the iterate's, w stays, and
        the subproblem is built again with their Hessian. True where that is done.

        LO stage 2 from the J_1-optimum: a first full step that leaves J_1 ≤ δ inactive takes ν to ~0, and the
        next Hessian without ν ∇²J_1 steps along J_1's curvature, where no step length reduces the violation
        (measured on authors-lo: |d| 3.2 with J_1 rising as ½α²·169 against a linear decrease of 3.5e-5·α; its
        QP's ν = 5.6e4, IPOPT's 6.7e4). Not after an elastic or a nearly degenerate QP (MULTIPLIER_LIMIT).
        """
        if self.status != "line_search_failed" or self.refreshed or self._multipliers_unusable(sol):
            return False
        self.refreshed = True
        self.lam = self._multipliers_of(sol, Ps)
        self.lam_b = self._bound_multipliers_of(sol)
        self.nu = np.maximum(sol.nu, 0.0)
        self.status, self.success = "max_iter", False
        return True

    def _take_step(self, alpha: float, sol: QPSolution, J_new: np.ndarray | None, Ps: np.ndarray | None) -> None:
        """w ← w + αd inside the bounds, the multipliers moved towards the QP's by α (see the rules below).

        ``J_new``: the objectives at the new iterate, for the rule BOUND_HOLD (None where the step had no line
        search: RTI, and a rounding-level step).
        """
        model = self.data.model
        self.refreshed = False
        w = clip(self.w + alpha * sol.d, model.lbw, model.ubw)
        w[: model.nx] = self.data.x0  # d_z0 = 0 up to the QP's rounding: keep z_0 = x̂ exact
        self.w, self.alpha = w, alpha
        if self._multipliers_unusable(sol):
            # An elastic step is a restoration step: its multipliers are the penalty's (|y| = μ on the relaxed
            # rows, anywhere in [−μ, μ] on the others), not estimates of the problem's, and used in the next
            # Hessian they wreck it (measured: |λ| 1e7 → 1e16 in four iterations). The iterate moves alone; so it
            # does after a nearly degenerate QP (MULTIPLIER_LIMIT).
            return
        y = self._multipliers_of(sol, Ps)
        self.lam = self.lam + alpha * (y - self.lam)
        self.lam_b = self.lam_b + alpha * (self._bound_multipliers_of(sol) - self.lam_b)
        nu = np.maximum(self.nu + alpha * (sol.nu - self.nu), 0.0)
        if J_new is not None and len(self.data.bounded) and not self.use_cone:  # the cone is no linearisation
            nu = np.where(self._bound_held(alpha, sol, J_new), self.nu, nu)
        self.nu = nu

    def _bound_held(self, alpha: float, sol: QPSolution, J_new: np.ndarray) -> np.ndarray:
        """Per bounded objective: whether the step keeps ν_j (BOUND_HOLD) instead of moving it to the QP's.

        The QP left the linearised bound inactive (ν_QP below BOUND_HOLD·ν_j), but after the step the slack
        δ_j − J_j is below |J_j − (J_j + α∇J_jᵀd)|, the error of the bound's linearisation at w (a corrected
        step's QP saw it shifted): the bound binds through its curvature. Measured on paper-lo at N = 40, LO stage 2 from the J_1-optimum with the previous step's
        ν ~ 5e4 … 2e6: the first QP's ν_1 was 1e-8 … 4e-6 and its full step left J_1 just above δ (+0.44) or
        just below it (−1.2e-5); with ν_1 ~ 0 the next Hessian had lost ν_1 ∇²J_1, its steps (|d| ~ 260-500)
        were cut to α ~ 1e-3 … 1e-6 with J_1 driven up to the filter's cap, and ν was rebuilt from ~0 over
        20-30 iterations, or not within max_iter (9 of 60 steps). With ν kept: 4-7 iterations, full steps.
        """
        b = list(self.data.bounded)
        ev = self.ev
        linearised = ev.J[b] + alpha * (ev.G[b] @ sol.d)
        dropped = sol.nu < BOUND_HOLD * self.nu
        return dropped & (self.data.delta - J_new[b] < np.abs(J_new[b] - linearised))

    def _finish_rti(self) -> None:
        """RTI: the objectives and the dynamics defects at the new iterate, one evaluation without derivatives.

        Where the step leaves dynamics defects above RTI_MAX_DEFECT, the iterate's states are replaced
        by the rollout of its inputs from x̂ (``rti_rollouts``): see RTI_MAX_DEFECT. The KKT residual stays the
        one at the point the step linearised at (the shifted plan), as acados' RTI computes none after its step:
        the new iterate's would take the derivatives the next step evaluates anyway (measured on paper-ws, CasADi's
        virtual machine: about a fifth of RTI's time per step).
        """
        data = self.data
        model = data.model
        t0 = time.perf_counter()
        J, g = model.values(self.w, data.x0, data.P)
        if not abs(g[1:]).max() <= RTI_MAX_DEFECT:
            Z = model.rollout(data.x0, self.w[model.iu])
            if np.isfinite(Z).all():
                self.w[model.iz] = Z
                self.lam = np.zeros_like(self.lam)  # the old ones belong to the discarded states
                self.n_rollout += 1
                J, _ = model.values(self.w, data.x0, data.P)
        self.t_eval += time.perf_counter() - t0
        self.J = J
        finite = np.isfinite(self.w).all() and np.isfinite(J).all()
        self.status, self.success = ("rti", True) if finite else ("evaluation_failed: non-finite iterate", False)
