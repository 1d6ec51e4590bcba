"""One MOMPC solve per sampling instant: Algorithm 1 (WS) or Algorithm 2 (LO), any backend.

WS-MOMPC: α from the logistic rule (15) (or the scenario's fixed α), then (14).
LO-MOMPC: (18a) for J1*, then (18b) with the relaxation (20), δ = J1* + ε.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from problems.mompc import MOMPCProblem
from problems.ocp import Guess, Scalarization
from solvers import Solver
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

    @property
    def solve_time_s(self) -> float:
        return sum(s["solve_time_s"] for s in self.stages)

    @property
    def iterations(self) -> int:
        return sum(s["iterations"] for s in self.stages)


def _stage_record(stage: str, r: SolveResult) -> dict:
    return {"stage": stage, "status": r.status, "success": r.success,
            "iterations": r.iterations, "solve_time_s": r.solve_time_s}


class MOMPCController:
    """Holds the warm-start state between sampling instants."""

    def __init__(self, problem: MOMPCProblem, solver: Solver) -> None:
        self.problem = problem
        self.solver = solver
        self.reset()

    def reset(self) -> None:
        self._plan: Guess | None = None  # the last applied plan (WS, or LO stage 2)
        self._stage1: Guess | None = None  # the last LO stage-1 solution

    def _guess(self, previous: Guess | None, z0: np.ndarray, P: np.ndarray) -> Guess:
        if previous is None:
            return self.problem.cold_start(z0, P)
        return previous.shifted()

    def _solve(self, z0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        """One backend call; an exception inside the backend becomes a failure status."""
        try:
            return self.solver.solve(self.problem.ocp, z0, P, scal, guess)
        except Exception as exc:  # noqa: BLE001 - a backend's bug must not end a closed loop
            status = f"error: {type(exc).__name__}: {exc}".splitlines()[0]
            return SolveResult.failure(self.solver.name, self.problem.ocp, guess, status)

    def decide(self, xi: np.ndarray, vs_prev: float, s_r0: float) -> Decision:
        """Solve the MOMPC problem at state ξ; s_r0 starts the speed reference."""
        pb = self.problem
        z0 = pb.augment(xi, vs_prev)
        P = pb.stage_parameters(s_r0)
        if pb.scenario.formulation == "ws":
            alpha = pb.logistic_alpha(xi)
            r = self._solve(z0, P, Scalarization((alpha, 1.0 - alpha)), self._guess(self._plan, z0, P))
            return self._finish(r, P, [_stage_record("ws", r)], alpha=alpha)

        r1 = self._solve(z0, P, Scalarization((1.0, 0.0)), self._guess(self._stage1, z0, P))
        stages = [_stage_record("lo1", r1)]
        if not r1.success:
            if self._stage1 is not None:
                self._stage1 = self._stage1.shifted()
            return self._fallback(r1, P, stages, f"stage 1: {r1.status}")
        self._stage1 = r1.as_guess()
        J1_star = float(r1.J[0])
        delta = pb.scenario.lo_delta(J1_star)
        # Stage 2 starts from the stage-1 solution; multipliers from the previous stage-2 solve.
        guess = Guess(r1.Z, r1.U)
        if self._plan is not None:
            prev = self._plan.shifted()
            guess = Guess(r1.Z, r1.U, prev.lam_dyn, prev.lam_u, prev.lam_z, prev.nu)
        r2 = self._solve(z0, P, Scalarization((0.0, 1.0), ((0, delta),)), guess)
        stages.append(_stage_record("lo2", r2))
        return self._finish(r2, P, stages, J1_star=J1_star, delta=delta)

    def _finish(self, r: SolveResult, P: np.ndarray, stages: list[dict], **extra) -> Decision:
        if not r.success:
            return self._fallback(r, P, stages, r.status, **extra)
        self._plan = r.as_guess()
        nu = float(r.nu[0]) if len(r.nu) else None
        return Decision(r.U[0].copy(), True, r.status, r, P, nu=nu, stages=stages, **extra)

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
