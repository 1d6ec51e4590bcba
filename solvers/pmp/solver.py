"""The PMP backend object: checks, the per-OCP sweeps, Newton / AL / C/GMRES, the result."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from solvers.compiled import per_ocp
from solvers.pmp.augmented import augmented_lagrangian
from solvers.pmp.cgmres import Update, continuation
from solvers.pmp.functions import Functions, Theta
from solvers.pmp.newton import newton, newton_homotopy
from solvers.result import SolveResult

if TYPE_CHECKING:
    from solvers.pmp import PMPOptions


# C/GMRES: a continuation step whose ‖H_ω‖∞ exceeds this times max(1, ‖∇f‖∞ at the start of the Newton solve
# that began the continuation) is corrected by Newton (option ``corrections``), and reported as a failure if
# that does not bring it back within. Measured on the closed loops: paper-ws's ‖H_ω‖∞ has median 1.2 and
# maximum 57 over 200 steps, at most 1.9e-3 of its scale 3.0e4 (and it tracks Newton's trajectory within 3e-2);
# paper-lo's stage 1 passed 1e-2 at step ~16 and reached 1e2 by step 30, where x was 1.99 against 0.57 for
# the converged backends (before drift was detected).
CONTINUATION_STATIONARITY = 1e-2
MIN_STATE_STEP = 1e-3  # C/GMRES: an update shortened below this fraction (states outside) is left to Newton


def _unsupported(ocp: OCP) -> str | None:
    """Why the PMP backends cannot solve this problem at all, or None.

    State bounds are log-barriers (inequalities) and an augmented Lagrangian (equalities, lb = ub:
    the terminal set (27)), solvers.pmp.states; a terminal inequality g(z_N) ≤ 0 is not implemented.
    """
    lbx, ubx = ocp.state_bounds()
    if ocp.terminal_inequality is not None:
        return "unsupported: terminal inequality"
    if np.any(ocp.lbu >= ocp.ubu):
        return "infeasible input bounds"
    if np.any(lbx > ubx):
        return "infeasible state bounds"
    return None


@dataclass
class _Outcome:
    """The returned iterate with its residual, states, costates and objectives."""

    U: np.ndarray
    F: np.ndarray
    Phi: float
    Z: np.ndarray
    Lam: np.ndarray
    J: np.ndarray
    status: str
    iterations: int
    ok: bool
    D: np.ndarray | None = None  # C/GMRES: the preconditioner's model curvature
    stats: dict[str, float] = field(default_factory=dict)
    scale: float = 1.0  # max(1, ‖∇f‖∞) at the start of the Newton solve that began the continuation (cold)
    checks: tuple[bool, float] | None = None  # the compiled update's own _checks of this iterate
    lam_u: np.ndarray | None = None  # the compiled update's bound multipliers at U


_SCALE = "scale"  # the memory's key of the drift rule's scale, beside the per-bounded-set (F_{t−1}, D, scale)


def _finite(out: _Outcome) -> bool:
    return bool(np.isfinite(out.Phi) and np.isfinite(out.F).all() and np.isfinite(out.Z).all())


def _checks(fun: Functions, out: _Outcome) -> tuple[bool, float]:
    """(ok, ‖F‖∞): F, Φ and Z finite and U, Z strictly inside their bounds; ‖F‖∞ NaN where not finite."""
    if out.checks is not None:
        return out.checks
    if not _finite(out):
        return False, float("nan")
    return fun.inside(out.U, out.Z), float(np.abs(out.F).max())


class PMPSolver:
    """PMP shooting: Newton or C/GMRES on the stationarity conditions (17e)."""

    def __init__(self, name: str, options: "PMPOptions", method: str = "newton") -> None:
        if method not in ("newton", "cgmres"):
            raise ScenarioError("solver", f"unknown PMP method {method!r} (known: newton, cgmres)")
        self.method = method
        self.name = name
        self.options = options
        # C/GMRES keeps (F_{t−1}, preconditioner diagonal) between calls: this solver's own state,
        # kept per OCP under this token (the compiled sweeps are shared by equal options).
        self._owner = object()

    # -- construction ---------------------------------------------------------------
    def _functions(self, ocp: OCP, bounded: tuple[int, ...]) -> Functions:
        jit = self.options.jit  # compiles Newton's step functions
        return per_ocp(ocp, ("pmp-functions", bounded, jit), lambda: Functions(ocp, bounded, jit))

    def _memory(self, ocp: OCP) -> dict:
        """C/GMRES: (F_{t−1}, D) per set of bounded objectives, kept from this solver's previous call."""
        return per_ocp(ocp, ("pmp-cgmres-memory", self._owner), dict)

    # -- solve ----------------------------------------------------------------------
    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """Solve the barrier PMP conditions (17) of min Σ c_i J_i (s.t. J_j ≤ δ_j) from ``guess``."""
        start = time.perf_counter()
        bounded = tuple(j for j, _ in scal.bounds)
        reason = per_ocp(ocp, ("pmp-support",), lambda: _unsupported(ocp))  # checks of the problem itself, once
        if reason is not None:
            return SolveResult.failure(self.name, ocp, guess, reason)
        data = [np.asarray(x0, float), np.asarray(P, float), np.asarray(scal.weights, float),
                np.asarray([d for _, d in scal.bounds], float), np.asarray(guess.U, float)]
        invalid = "invalid input: non-finite data"
        continuing = self.method == "cgmres" and not bounded
        memory = self._memory(ocp) if continuing else {}
        updating = continuing and bounded in memory and guess.lam_dyn is not None
        # The compiled update checks its own data (x̂, P, c, U; no bounds δ without bounded objectives).
        if not updating and not all(np.isfinite(a).all() for a in data):
            return SolveResult.failure(self.name, ocp, guess, invalid)
        fun = self._functions(ocp, bounded)
        theta = Theta(data[0], data[1].T, data[2], data[3])
        # The KKT step on the state equalities in Newton (solvers.pmp.functions.kkt_step), from warm starts only: from
        # authors-lo-section5's cold start (the barrier homotopy, relaxed) it converged to another local solution of
        # stage 1 (objective 64728 against IPOPT's 64660, which μ fixed per inner solve finds). In pmp-cgmres's
        # restarts and corrections too since Newton's projected search path and restart (solvers.pmp.newton,
        # solvers.pmp.augmented): 100 closed-loop steps, failed (iterations), μ fixed per inner solve → KKT steps:
        # paper-lo-terminal 6 (8931) → 2 (4416), authors-lo-section5 5 (4778) → 3 (3317); before those two, the KKT
        # steps had failed 91 of paper-lo-terminal's 100 steps there.
        theta.kkt = guess.lam_dyn is not None
        if self.options.time_limit > 0:
            theta.deadline = start + self.options.time_limit
        kept = memory.pop(bounded, None)
        if updating:
            theta.mu, theta.rho_x = kept[3], kept[4]
            out, U = self._update(ocp, fun, data[4].T, theta, *kept[:3])
            if out is None:
                memory[bounded] = kept  # as if never called, the memory too
                return SolveResult.failure(self.name, ocp, guess, invalid)
        else:
            U = fun.push_inside(data[4].T)
            # Newton's own tolerance scale, kept for the continuation's drift rule. A warm restart (after a
            # drift) keeps the scale the continuation began with: at a guess next to the solution the gradient
            # is 2-3 orders smaller (11 … 155 at the restarts of a start 5 m off the sinusoid, against 3.0e4 at
            # paper-ws's cold start), and the continuation's usual ‖H_ω‖∞ of 0.2 … 2 then failed about every
            # other step, each failure a restart that set the scale again.
            scale = memory.get(_SCALE) if continuing and guess.lam_dyn is not None else None
            if scale is None:
                scale = max(1.0, float(np.max(np.abs(fun.gradient(U, theta))))) if continuing else 1.0
            if continuing:
                memory[_SCALE] = scale
            out = self._converge(fun, U, theta, guess, continuing)
            out.scale = scale
        inside, stationarity = _checks(fun, out)
        if out.ok and not inside:
            out.ok, out.status = False, "non-finite or infeasible iterate"
        if updating:
            drift = stationarity if out.ok else float("inf")
            # With state equalities the update moves μ too, by ρ_x g (below): that step is held to the same bound
            # (μ + ρ_x g, like H_ω, is a gradient of Φ: the AL term's share of λ_N). ‖H_ω‖∞ alone let 9 of
            # authors-lo-section5's 100 updates pass at 96 … 448 (bound 450) with ρ_x ‖g‖∞ = 1.2e3 … 4.8e4 (J1 2.8 …
            # 227, where Newton from them finds 0.13 … 1.2): μ, ~4 at the converged solves, jumped by that, the next
            # update drifted past correction (5 failed steps) and the restarts from that μ hit max_iter (5 more).
            # Held to it: 15 → 5 failed steps there, paper-lo-terminal 8 → 6.
            jump = theta.rho_x * float(np.max(np.abs(fun.states.residual(out.Z)))) if (
                out.ok and fun.states.equalities) else 0.0
            if max(drift, jump) > CONTINUATION_STATIONARITY * out.scale:
                # The update has left the solution it tracks (a jump of the state, e.g. measurement noise,
                # moves the solution further than one linearised step reaches): Newton at this state,
                # from the update where it is usable, else from the guess.
                out = self._correct(fun, out, out.U if out.ok else U, theta, drift, jump)
                stationarity = _checks(fun, out)[1]
        if updating and fun.states.equalities:
            # The state equalities' multipliers: one first-order update per step, μ ← μ + ρ_x g (no outer loop)
            theta.mu = theta.mu + theta.rho_x * fun.states.residual(out.Z).T
        if out.ok and continuing:
            # The continuation keeps the initial penalty, not the one the AL loop grew to (1e8 … 1e10 from a cold
            # start): at the AL's solution g = 0 and the solution is the same for every ρ_x, and the stiffer
            # penalty's curvature is not followed by one GMRES(k) update per step.
            memory[bounded] = (out.F, out.D, out.scale, theta.mu, min(theta.rho_x, self.options.al_rho_states))
        out.stats.update({"stationarity": stationarity,
                          "gamma": self.options.gamma})
        return self._result(out, fun, theta, time.perf_counter() - start)

    def _update(self, ocp: OCP, fun: Functions, guess: np.ndarray, theta: Theta, F_prev: np.ndarray, D: np.ndarray,
                scale: float) -> tuple[_Outcome | None, np.ndarray]:
        """(outcome, U_s): one C/GMRES continuation update from the shifted guess, one compiled call
        (solvers.pmp.cgmres); U_s the guess pushed inside the input bounds (InputBounds.push_inside).

        The call checks the data and the guess: (None, guess) where they are not finite; a guess on or
        beyond an input bound (rare: the shifted guess is an update's, strictly inside) is pushed inside and
        the update made again from there. With state bounds, an update whose rollout leaves their interior
        is shortened, U_s + α ΔU with α = 1/2, 1/4, … (the states are nonlinear in U: no fraction-to-boundary
        rule applies); where U_s is itself outside, no α helps and the update is not ok (Newton corrects it).
        """
        o = self.options
        step = continuation(ocp, o.krylov_dim, o.jit)

        def update(U: np.ndarray) -> Update:
            return step(U, theta.x0, theta.P, theta.c, F_prev, D, o.gamma, o.zeta_dt, o.fd_step, theta.mu, theta.rho_x)

        r = update(guess)
        if not r.data_finite:
            return None, guess
        if r.guess_inside:
            U = np.array(guess)  # push_inside's copy, without its test: the call made it
        else:
            U = fun.push_inside(guess)
            r = update(U)
        stats = {"gmres_iterations": float(step.krylov_dim), "gmres_residual": r.gmres_residual}
        checks = (r.finite and r.inside and r.states_inside, r.stationarity if r.finite else float("nan"))
        out = _Outcome(r.U, r.F, r.Phi, r.Z, r.Lam, r.J, "continuation step", 1, True, D, stats, scale, checks,
                       r.lam_u)
        if r.states_inside:
            return out, U
        out.ok = False
        if fun.states.inside(fun.residual(U, theta, o.gamma)[2]):  # the guess is inside: shorten towards it
            alpha = 0.5
            while alpha >= MIN_STATE_STEP:
                trial = U + alpha * (r.U - U)  # inside the input bounds too: a convex combination
                F, Phi, Z, Lam, J = fun.residual(trial, theta, o.gamma)
                if fun.states.inside(Z):
                    return _Outcome(trial, F, Phi, Z, Lam, J, f"continuation step (shortened to {alpha:g}: states)",
                                    1, True, D, stats, scale), U
                alpha *= 0.5
        return out, U

    def _correct(self, fun: Functions, out: _Outcome, U: np.ndarray, theta: Theta, drift: float,
                 jump: float = 0.0) -> _Outcome:
        """At most ``corrections`` Newton iterations from U at the current data after an update past the drift bound
        (``drift`` = its ‖H_ω‖∞, ``jump`` = ρ_x ‖g‖∞, the step of the state equalities' multipliers it implies).

        A success when they bring ‖H_ω‖∞ within the bound (ρ_x ‖g‖∞ is not held to it there: at Newton's
        solution of the AL problem μ + ρ_x g is the method of multipliers' own step): the continuation goes on
        from the corrected solution, with the preconditioner's curvature taken there. Otherwise "continuation
        drift", and the next call starts over with Newton (nothing is kept for it).
        """
        o = self.options
        bound = CONTINUATION_STATIONARITY * out.scale
        measure = f"‖H_ω‖∞ = {drift:.2e}" if drift > bound else f"ρ_x ‖g‖∞ = {jump:.2e}"
        drifted = (f"continuation drift: {measure} > {CONTINUATION_STATIONARITY:g}·{out.scale:.3g}"
                   if np.isfinite(drift) else "non-finite or infeasible iterate")
        if o.corrections == 0:
            out.ok, out.status = False, drifted
            return out
        U, newton_status, iters, _ = newton(fun, U, theta, o, o.gamma, max_iter=o.corrections)
        F, Phi, Z, Lam, J = fun.residual(U, theta, o.gamma)
        fixed = _Outcome(U, F, Phi, Z, Lam, J, drifted, out.iterations + iters, False, out.D, out.stats, out.scale)
        after = float(np.max(np.abs(F))) if _finite(fixed) else float("nan")
        newton_iterations = f"{iters} Newton iteration{'s' if iters != 1 else ''}"
        if iters > 0 and fun.inside(U, Z) and after <= bound:
            fixed.ok, fixed.D = True, self._curvature(fun, U, theta)
            before = "" if drift > bound else f"{measure}; "  # the multipliers' step set it off
            fixed.status = f"continuation corrected: {before}‖H_ω‖∞ = {drift:.2e} → {after:.2e} by {newton_iterations}"
        else:
            fixed.status = f"{drifted}; {after:.2e} after {newton_iterations} ({newton_status})"
        return fixed

    def _curvature(self, fun: Functions, U: np.ndarray, theta: Theta) -> np.ndarray:
        """The preconditioner's model curvature: the diagonal of the Jacobian at U less the barrier's, floored."""
        D = np.abs(fun.model_curvature(U, theta, self.options.gamma).ravel(order="F"))
        return np.maximum(D, 1e-8 * max(1.0, float(np.max(D))))

    def _converge(self, fun: Functions, U: np.ndarray, theta: Theta, guess: Guess, continuing: bool) -> _Outcome:
        """Newton to convergence (with the AL loop for objective bounds); C/GMRES's first call too."""
        gamma = self.options.gamma
        if fun.bounded or fun.states.equalities:
            U, status, iters, ok = augmented_lagrangian(fun, U, theta, guess, self.options)
        else:
            U, status, iters, ok = newton_homotopy(fun, U, theta, self.options, cold=guess.lam_dyn is None)
        # kept per stage and input for the following updates
        D = self._curvature(fun, U, theta) if continuing and ok else None
        F, Phi, Z, Lam, J = fun.residual(U, theta, gamma)
        return _Outcome(U, F, Phi, Z, Lam, J, status, iters, ok, D)

    def _result(self, out: _Outcome, fun: Functions, theta: Theta, elapsed: float) -> SolveResult:
        J = out.J.ravel()
        return SolveResult(
            solver=self.name, status=out.status, success=out.ok, Z=out.Z.T, U=out.U.T, J=J,
            objective=float(np.dot(theta.c, J)), iterations=out.iterations, solve_time_s=elapsed,
            lam_dyn=-out.Lam.T,
            lam_u=(fun.bound_multipliers(out.U, self.options.gamma) if out.lam_u is None else out.lam_u).T,
            lam_z=fun.states.multipliers(out.Z, self.options.gamma, theta.mu), nu=theta.nu.copy(), stats=out.stats,
        )
