"""Single-solve and horizon-scaling studies over backend configurations (tidy rows, one per solve).

Solve study: at states sampled from a reference closed loop, every configuration solves
the same problems as the reference (IPOPT at tol 1e-10): the WS problem (14), or LO
stage 1 (18a) and stage 2 (18b) with the reference's δ, each from a cold start and from
a warm start (the reference's solution at the previous sampling instant, shifted, with
its multipliers). Each row carries the objective and U gaps to the reference and the KKT
residual of the solution computed from the problem (bench/kkt.py), not taken from the
backend.

Scaling study: a short closed loop per horizon N; the per-step solve times after the
first ``warmup`` steps (warm starts only).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from bench.closed_loop import ClosedLoopLog, run_closed_loop
from bench.kkt import kkt_report
from problems.build import build_problem
from problems.problem import MOMPCProblem
from problems.ocp import Guess, Scalarization
from solvers import Configuration, guarded_solve, reference
from solvers.result import SolveResult

SOLVE_COLUMNS = (
    "scenario", "solver", "backend", "case", "start", "step", "t", "status", "success", "solve_time_s",
    "iterations", "objective", "ref_objective", "objective_gap_rel", "u_gap_rel", "kkt", "agrees", "agreement_tol",
)
SCALING_COLUMNS = (
    "scenario", "solver", "backend", "horizon", "steps", "failed_steps", "median_step_s", "p95_step_s",
    "max_step_s", "median_iterations", "status",
)


@dataclass
class StudyProblem:
    """One scalarised problem at one state, with the reference's answer."""

    case: str
    z0: np.ndarray
    P: np.ndarray
    scal: Scalarization
    warm: Guess | None
    ref: SolveResult


def problems_at(problem: MOMPCProblem, log: ClosedLoopLog, k: int, ref_solver) -> list[StudyProblem]:
    """The problems of step k (s_r,0 = s(t_k)), warm-started from the reference at step k − 1."""
    out = []
    prev: dict[str, SolveResult] = {}
    for j in (k - 1, k):
        if j < 0:
            continue
        xi, vs_prev = log.state(j)
        z0, P = problem.augment(xi, vs_prev), problem.stage_parameters(xi[6])
        cold = problem.cold_start(z0, P)
        if problem.scenario.formulation == "ws":
            a = problem.logistic_alpha(xi)
            cases = [("ws", Scalarization((a, 1 - a)))]
        else:
            cases = [("lo1", Scalarization((1.0, 0.0)))]
        now: dict[str, SolveResult] = {}
        for case, scal in cases:
            ref = guarded_solve(ref_solver, problem.ocp, z0, P, scal, cold)
            now[case] = ref
            if j == k:
                out.append(StudyProblem(case, z0, P, scal, prev[case].as_guess().shifted() if case in prev else None, ref))
        if problem.scenario.formulation == "lo" and now["lo1"].success:
            r1 = now["lo1"]
            scal = Scalarization((0.0, 1.0), ((0, problem.scenario.lo_delta(float(r1.J[0]))),))
            ref = guarded_solve(ref_solver, problem.ocp, z0, P, scal, Guess(r1.Z, r1.U))
            now["lo2"] = ref
            if j == k:
                warm = None
                if "lo2" in prev:
                    p = prev["lo2"].as_guess().shifted()
                    warm = Guess(r1.Z, r1.U, p.lam_dyn, p.lam_u, p.lam_z, p.nu)
                out.append(StudyProblem("lo2", z0, P, scal, warm, ref))
        prev = now
    return out


def _row(problem: MOMPCProblem, config: Configuration, pb: StudyProblem, start: str, r: SolveResult, step: int) -> dict:
    f_ref = pb.ref.objective if pb.ref.success else math.nan
    finite = r.success and np.all(np.isfinite(r.U))
    gap = (r.objective - f_ref) / max(1.0, abs(f_ref)) if finite else math.nan
    u_gap = float(np.linalg.norm(r.U - pb.ref.U) / max(1e-12, np.linalg.norm(pb.ref.U))) if finite else math.nan
    kkt = kkt_report(problem.ocp, pb.z0, pb.P, pb.scal, r.U, r.nu if len(r.nu) else None).worst if finite else math.nan
    return {
        "scenario": problem.scenario.name, "solver": config.label, "backend": config.solver, "case": pb.case,
        "start": start, "step": step, "t": step * problem.scenario.dt, "status": r.status, "success": bool(r.success),
        "solve_time_s": r.solve_time_s, "iterations": r.iterations, "objective": r.objective,
        "ref_objective": f_ref, "objective_gap_rel": gap, "u_gap_rel": u_gap, "kkt": kkt,
        "agrees": bool(finite and abs(gap) <= config.agreement_tol), "agreement_tol": config.agreement_tol,
    }


def solve_study(problem: MOMPCProblem, log: ClosedLoopLog, configs: Iterable[Configuration],
                steps: Iterable[int], progress: Callable[[str], None] | None = None) -> list[dict]:
    """Rows of SOLVE_COLUMNS: every configuration on the problems of the sampled steps of ``log``."""
    ref_solver = reference().make()
    problems = {k: problems_at(problem, log, k, ref_solver) for k in steps if k < len(log.rows) - 1}
    rows = []
    for config in configs:
        if config.closed_loop_only:
            continue
        if progress:
            progress(f"solve study {problem.scenario.name}: {config.label}")
        try:
            solver = config.make()
        except Exception as exc:  # noqa: BLE001 - recorded, the study goes on
            status = f"error: {exc}".splitlines()[0]
            for k, pbs in problems.items():
                for pb in pbs:
                    for start in ("cold", "warm"):
                        rows.append(_row(problem, config, pb, start, SolveResult.failure(
                            config.label, problem.ocp, Guess(pb.ref.Z, pb.ref.U), status), k))
            continue
        for k, pbs in problems.items():
            for pb in pbs:
                starts = [("cold", problem.cold_start(pb.z0, pb.P))] + ([("warm", pb.warm)] if pb.warm else [])
                for start, guess in starts:
                    rows.append(_row(problem, config, pb, start, guarded_solve(solver, problem.ocp, pb.z0, pb.P, pb.scal, guess), k))
    return rows


def scaling_study(problem: MOMPCProblem, configs: Iterable[Configuration], horizons: Iterable[int],
                  steps: int = 30, warmup: int = 5, progress: Callable[[str], None] | None = None,
                  budget_s: float = 60.0) -> list[dict]:
    """Rows of SCALING_COLUMNS: warm closed-loop step times over the horizon N.

    A configuration is not run at the next N when its run at this N, projected, would exceed
    ``budget_s``; its row says so. The projection scales the warm steps' solve time by the cube
    of the ratio of the horizons (a dense factorisation's growth) and the rest of the wall time
    (building, code generation and compilation, mostly in the first step) by the ratio itself:
    a solver whose C code takes seconds to generate is not taken for one that scales badly.
    The study stays bounded when a method does.
    """
    rows = []
    over: dict[str, str] = {}
    horizons = sorted(horizons)
    for N in horizons:
        pb = build_problem(problem.scenario.with_(horizon=N))
        for config in configs:
            row = {"scenario": pb.scenario.name, "solver": config.label, "backend": config.solver, "horizon": N}
            if config.label in over:
                rows.append({**row, "steps": 0, "failed_steps": 0, "status": over[config.label]})
                continue
            if progress:
                progress(f"scaling {pb.scenario.name} N = {N}: {config.label}")
            started = time.perf_counter()
            try:
                log = run_closed_loop(pb, config.make(), steps=steps)
            except Exception as exc:  # noqa: BLE001
                rows.append({**row, "steps": 0, "failed_steps": steps, "status": f"error: {exc}".splitlines()[0]})
                continue
            wall = time.perf_counter() - started
            warm_s = float(sum(r["solve_time_s"] for r in log.rows[1:-1]))
            later = [n for n in horizons if n > N]
            if later:
                ratio = later[0] / N
                projected = warm_s * ratio**3 + (wall - warm_s) * ratio
                if projected > budget_s:
                    over[config.label] = (f"not run: {warm_s:.1f} s of warm steps and {wall - warm_s:.1f} s of "
                                          f"building at N = {N}, projected {projected:.0f} s at N = {later[0]} "
                                          f"(solves as N³, building as N), over the {budget_s:g} s budget")
            applied = log.rows[warmup:-1]
            times = np.array([r["solve_time_s"] for r in applied], dtype=float)
            rows.append({
                **row, "steps": len(applied), "failed_steps": int(sum(not r["success"] for r in applied)),
                "median_step_s": float(np.median(times)), "p95_step_s": float(np.percentile(times, 95)),
                "max_step_s": float(np.max(times)),
                "median_iterations": float(np.median([r["iterations"] for r in applied])), "status": "",
            })
    return rows
