"""One MOMPC solve per sampling instant: Algorithm 1 (WS) or Algorithm 2 (LO), any backend.

WS-MOMPC: α from the logistic rule (15) (or the scenario's fixed α), then (14).
LO-MOMPC: (18a) for J1*, then (18b) with the relaxation (20), δ = J1* + ε.

Section V (``coordinates = "error"``, docs/section5.md): WS with ``alpha_rule =
"subproblem"`` solves the α-subproblem (28) before (27); LO with ``epsilon_rule =
"theorem3"`` sets ε by Theorem 3's rule. Their own numbers go in Decision.controller
(logged as ``ctrl_<key>`` columns, apart from the backend's ``stat_<key>``; CONTROLLER_STATS).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from problems.problem import MOMPCProblem
from problems.ocp import Guess, Scalarization
from solvers import Solver, guarded_solve
from solvers.result import SolveResult


@dataclass
class Decision:
    """What one sampling instant produced."""

    omega: np.ndarray  # input applied on [t, t + dt)
    success: bool
    status: str
    result: SolveResult  # the last stage solved (its iterate, when it failed)
    P: np.ndarray  # stage parameters (s_r, ṡ_r)
    alpha: float | None = None
    nu: float | None = None
    J1_star: float | None = None
    delta: float | None = None
    stages: list[dict] = field(default_factory=list)
    controller: dict[str, float] = field(default_factory=dict)  # the controller's own numbers (CONTROLLER_STATS)

    @property
    def solve_time_s(self) -> float:
        return sum(s["solve_time_s"] for s in self.stages)

    @property
    def iterations(self) -> int:
        return sum(s["iterations"] for s in self.stages)

    @property
    def stats(self) -> dict[str, float]:
        """The backend's stats of ``result``, its times (keys ending in ``_s``) summed over the stages as
        ``solve_time_s`` is: a step's QP-solver time then compares with its solve time, LO's two stages too."""
        out = {key: float(v) for key, v in self.result.stats.items()}
        for key in out:
            if key.endswith("_s"):
                out[key] = sum(float(s["stats"].get(key, 0.0)) for s in self.stages)
        return out


def _stage_record(stage: str, r: SolveResult) -> dict:
    return {"stage": stage, "status": r.status, "success": r.success,
            "iterations": r.iterations, "solve_time_s": r.solve_time_s, "stats": dict(r.stats)}


class MOMPCController:
    """Holds the warm-start state between sampling instants."""

    def __init__(self, problem: MOMPCProblem, solver: Solver) -> None:
        self.problem = problem
        self.solver = solver
        self.reset()

    def reset(self) -> None:
        self._plan: Guess | None = None  # the last applied plan (WS, or LO stage 2)
        self._stage1: Guess | None = None  # the last LO stage-1 solution
        self._ws_prev: tuple[float, Guess] | None = None  # (28): α*₋₁ and its solution, after a success
        self._last_step: tuple[np.ndarray, np.ndarray] | None = None  # Theorem 3: (z₋₁,₀, ω applied)

    def _guess(self, previous: Guess | None, z0: np.ndarray, P: np.ndarray) -> Guess:
        if previous is None:
            return self.problem.cold_start(z0, P)
        return previous.shifted()

    def _solve(self, z0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """One backend call: an exception inside the backend, or a problem outside its record's
        capabilities (e.g. a terminal inequality), becomes a failure status (solvers.guarded_solve)."""
        return guarded_solve(self.solver, self.problem.ocp, z0, P, scal, guess)

    def decide(self, xi: np.ndarray, vs_prev: float, s_r0: float) -> Decision:
        """Solve the MOMPC problem at state ξ; s_r0 starts the speed reference."""
        pb = self.problem
        z0 = pb.augment(xi, vs_prev)
        P = pb.stage_parameters(s_r0)
        if pb.scenario.formulation == "ws" and pb.scenario.alpha_rule == "subproblem":
            return self._decide_alpha_subproblem(xi, z0, P)
        if pb.scenario.formulation == "ws":
            alpha = pb.logistic_alpha(xi)
            r = self._solve(z0, P, Scalarization((alpha, 1.0 - alpha)), self._guess(self._plan, z0, P))
            return self._finish(r, P, [_stage_record("ws", r)], alpha=alpha)

        r1 = self._solve(z0, P, Scalarization((1.0, 0.0)), self._guess(self._stage1, z0, P))
        stages = [_stage_record("lo1", r1)]
        if not r1.success:
            if self._stage1 is not None:
                self._stage1 = self._stage1.shifted()
            self._last_step = None  # Theorem 3's ε needs the previous solution's first input
            return self._fallback(r1, P, stages, f"stage 1: {r1.status}")
        self._stage1 = r1.as_guess()
        J1_star = float(r1.J[0])
        delta = pb.scenario.lo_delta(J1_star)
        if pb.scenario.epsilon_rule == "theorem3":
            return self._decide_theorem3(z0, P, r1, stages)
        r2 = self._solve(z0, P, Scalarization((0.0, 1.0), ((0, delta),)), self._stage2_guess(r1))
        stages.append(_stage_record("lo2", r2))
        return self._finish(r2, P, stages, J1_star=J1_star, delta=delta)

    def _stage2_guess(self, r1: SolveResult) -> Guess:
        """Stage 2 starts from the stage-1 solution, with the multipliers of the previous stage-2 solve."""
        if self._plan is None:
            return Guess(r1.Z, r1.U)
        prev = self._plan.shifted()
        return Guess(r1.Z, r1.U, prev.lam_dyn, prev.lam_u, prev.lam_z, prev.nu)

    def _finish(self, r: SolveResult, P: np.ndarray, stages: list[dict], **extra) -> Decision:
        if not r.success:
            return self._fallback(r, P, stages, r.status, **extra)
        self._plan = r.as_guess()
        nu = float(r.nu[0]) if len(r.nu) else None
        return Decision(r.U[0].copy(), True, r.status, r, P, nu=nu, stages=stages, **extra)

    @property
    def plan(self) -> Guess | None:
        """The last applied plan (WS, or LO stage 2): the next step's warm start."""
        return self._plan

    def state(self) -> tuple:
        """The warm-start state between sampling instants, to be given back to :meth:`restore`."""
        return (self._plan, self._stage1, self._ws_prev, self._last_step)

    def restore(self, state: tuple) -> None:
        """Return to a state taken with :meth:`state` (e.g. to time one step repeatedly)."""
        self._plan, self._stage1, self._ws_prev, self._last_step = state

    def _fallback(self, r: SolveResult, P: np.ndarray, stages: list[dict], status: str, **extra) -> Decision:
        """A failed solve: apply the first input of the shifted previous plan, clipped to the bounds.

        Before any plan exists, the cold start's first input (zero forces, the nominal path input).
        """
        ocp = self.problem.ocp
        if self._plan is not None:
            self._plan = self._plan.shifted()
            omega = self._plan.U[0]
        else:
            omega = self.problem.nominal_inputs(P)[0]
        omega = np.clip(omega, ocp.lbu, ocp.ubu)
        return Decision(omega, False, status, r, P, stages=stages, **extra)

    # -- Section V ----------------------------------------------------------------------
    def _decide_alpha_subproblem(self, xi: np.ndarray, z0: np.ndarray, P: np.ndarray) -> Decision:
        """(28) then (27): the weight closest to α_d (15) whose optimal J_W stays within J_α.

        f_α(α − α_d) = (α − α_d)², so α* is the feasible α nearest α_d. J_W*(α) is concave
        in α (a minimum of functions affine in α), so {α : J_W*(α) ≤ J_α} is [0, 1] less one
        open interval; α*₋₁ is feasible by the shift argument of Theorem 2. α_d is tried
        first; if it is not feasible, α*₋₁, then bisection on the segment between them
        (ALPHA_BISECTIONS halvings) for the boundary nearest α_d on α*₋₁'s side.
        J_α = a*₋₁ᵀ J(Ũ⁰, ξ̃), Ũ⁰ the previous solution shifted with κ(ξ̃₋₁,N) appended.
        """
        pb, ocp = self.problem, self.problem.ocp
        alpha_d = pb.logistic_alpha(xi)
        if self._ws_prev is None:  # t = 0, or after a failed step: no shifted sequence to compare with
            r = self._solve(z0, P, Scalarization((alpha_d, 1.0 - alpha_d)), self._guess(self._plan, z0, P))
            return self._finish_ws(r, P, [_stage_record("ws", r)], alpha_d, alpha_d, np.nan, np.nan, {})
        alpha_prev, plan = self._ws_prev
        Z0, U0 = self._shifted_candidate(plan, z0)
        J_alpha = float(np.dot((alpha_prev, 1.0 - alpha_prev), ocp.evaluate(Z0, U0, P)))
        shift_stats = {"shift_terminal_error": self._terminal_error(Z0[-1], P[-1])}
        prev = plan.shifted()
        guess = Guess(Z0, U0, prev.lam_dyn, prev.lam_u, prev.lam_z, prev.nu)
        stages: list[dict] = []

        def solve(alpha: float) -> SolveResult:
            r = self._solve(z0, P, Scalarization((alpha, 1.0 - alpha)), guess)
            stages.append(_stage_record("ws", r))
            return r

        def feasible(r: SolveResult) -> bool:
            return r.success and r.objective <= J_alpha + ALPHA_RTOL * max(1.0, abs(J_alpha))

        r = solve(alpha_d)
        if feasible(r):
            return self._finish_ws(r, P, stages, alpha_d, alpha_d, J_alpha, 1.0, shift_stats)
        r_d = r
        r = solve(alpha_prev) if alpha_prev != alpha_d else r_d
        if not feasible(r):
            # (28) has no feasible α found: keep α*₋₁ (the weight of the proof) and report it.
            best, alpha = (r, alpha_prev) if r.success else (r_d, alpha_d)
            return self._finish_ws(best, P, stages, alpha, alpha_d, J_alpha, 0.0, shift_stats)
        lo, hi, r_lo = alpha_prev, alpha_d, r
        for _ in range(ALPHA_BISECTIONS):
            mid = 0.5 * (lo + hi)
            r = solve(mid)
            if feasible(r):
                lo, r_lo = mid, r
            else:
                hi = mid
        return self._finish_ws(r_lo, P, stages, lo, alpha_d, J_alpha, 1.0, shift_stats)

    def _shifted_candidate(self, plan: Guess, z0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ũ⁰ = col(ω*₋₁,₁, …, ω*₋₁,N−1, κ(ξ̃*₋₁,N)) of the proofs, rolled out from the current z0."""
        U0 = np.vstack([plan.U[1:], self.problem.kappa(plan.Z[-1])])
        return self.problem.ocp.rollout(z0, U0), U0

    def _terminal_error(self, zN: np.ndarray, pN: np.ndarray) -> float:
        """How far z_N lies outside the terminal set: whether Ũ⁰ is feasible.

        The ∞-norm distance outside the terminal bounds; with a terminal inequality g_N ≤ 0
        (``terminal = "lqr"``: g_N = ξ̃ᵀPξ̃/c − 1) the larger of that and max(0, g_N).
        """
        ocp = self.problem.ocp
        lb, ub = ocp.terminal_bounds
        err = float(np.max(np.maximum(0.0, np.maximum(lb - zN, zN - ub)), initial=0.0))
        if ocp.terminal_inequality is not None:
            g = np.asarray(ocp.terminal_inequality(zN, pN)).ravel()
            err = max(err, float(np.max(np.maximum(0.0, g), initial=0.0)))
        return err

    def _finish_ws(self, r: SolveResult, P: np.ndarray, stages: list[dict], alpha: float, alpha_d: float,
                   J_alpha: float, feasible: float, shift_stats: dict[str, float]) -> Decision:
        ctrl = {"alpha_d": alpha_d, "J_alpha": J_alpha, "alpha_feasible": feasible,
                "alpha_solves": float(len(stages)), **shift_stats}
        d = self._finish(r, P, stages, alpha=alpha, controller=ctrl)
        self._ws_prev = (alpha, r.as_guess()) if d.success else None
        return d

    def _decide_theorem3(self, z0: np.ndarray, P: np.ndarray, r1: SolveResult, stages: list[dict]) -> Decision:
        """(30b) with Theorem 3's ε = L1(ξ̃₋₁,₀, ω̃*₋₁,₀) − ξ̃ᵀ Q_ε ξ̃, clamped.

        ε = max(0, min(ε_raw, epsilon_max) + epsilon_offset): the upper clamp and the
        constant are the authors' code's (15 and 5 there; off by default: no upper clamp,
        offset 0). ε < 0 would make (30b) infeasible; ε = 0 keeps the proof's bound
        J1(Ũ*) ≤ J1*. At t = 0 (no previous step) ε follows the scenario's fixed rule (20).
        Should stage 2 fail, the stage-1 solution is applied: it is feasible for (30b).
        """
        pb = self.problem
        J1_star = float(r1.J[0])
        shift_stats: dict[str, float] = {}
        if self._last_step is None:
            eps_raw = pb.scenario.lo_delta(J1_star) - J1_star
        else:
            eps_raw = pb.theorem3_epsilon(*self._last_step, z0)
            Z0, U0 = self._shifted_candidate(self._plan, z0)
            shift_stats = {"J1_shift": float(pb.ocp.evaluate(Z0, U0, P)[0]),
                           "shift_terminal_error": self._terminal_error(Z0[-1], P[-1])}
        if self._last_step is None:
            eps = max(0.0, eps_raw)
        else:
            sc = pb.scenario
            capped = eps_raw if sc.epsilon_max is None else min(eps_raw, sc.epsilon_max)
            eps = max(0.0, capped + sc.epsilon_offset)
        delta = J1_star + eps
        r2 = self._solve(z0, P, Scalarization((0.0, 1.0), ((0, delta),)), self._stage2_guess(r1))
        stages.append(_stage_record("lo2", r2))
        stage2_ok = r2.success
        r = r2 if stage2_ok else replace(r1, status=f"stage 2: {r2.status}; stage-1 plan applied")
        ctrl = {"epsilon_raw": eps_raw, "epsilon": delta - J1_star, "stage2_success": float(stage2_ok), **shift_stats}
        d = self._finish(r, P, stages, J1_star=J1_star, delta=delta, controller=ctrl)
        self._last_step = (z0.copy(), d.omega.copy())
        return d


ALPHA_BISECTIONS = 5  # (28): halvings of [α*₋₁, α_d]; α* is then within |α_d − α*₋₁|/32 of the boundary
ALPHA_RTOL = 1e-6  # (28): J_W*(α) ≤ J_α + ALPHA_RTOL · max(1, |J_α|), the tolerance of bench/theorems.py


# The controller's own numbers per step (Decision.controller, logged as ctrl_<key>): (unit, meaning).
CONTROLLER_STATS = {
    "alpha_d": ("-", "(28): the logistic weight α_d of (15) that the α-subproblem starts from"),
    "J_alpha": ("-", "(28): J_α, the previous weights' objective of the shifted previous plan"),
    "alpha_feasible": ("-", "(28): 1 when a feasible α was found, else 0"),
    "alpha_solves": ("-", "(28): WS solves this step took"),
    "shift_terminal_error": ("-", "distance of the shifted plan's z_N outside the terminal set (∞-norm)"),
    "epsilon_raw": ("-", "Theorem 3's ε before the clamps (at 0, at epsilon_max) and the offset"),
    "epsilon": ("-", "ε applied: δ − J1*"),
    "stage2_success": ("-", "Theorem 3: 1 when LO stage 2 succeeded, else 0 (stage 1's plan applied)"),
    "J1_shift": ("-", "Theorem 3: J1 of the shifted previous plan"),
}
