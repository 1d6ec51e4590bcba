"""Remark 2, measured: the LO sweep over ε and the WS sweep over α trace one Pareto front.

LO trace: J1* from (18a), then for each ε the stage-2 solution of (22) with δ = J1* + ε,
its ν and α = ν/(1+ν) (Theorem 1), the map ε ↦ ν ↦ α. WS trace: (21) from a cold start
for each α on its own grid (uniform on [0, 1] by default, independent of the LO trace), the
way WS is used. The default ε grid is 0 (the front's J1* end, where no constraint
qualification holds) and a log-spaced grid up to 1.5 times the span J1(U2) − J1*. Two measures of agreement, in the (J1, J2) plane with
each objective scaled by its range over both traces:

- ``dist``: distance from each point to the polyline of the other trace (it includes the
  chord error of the polyline, O(h²) in the grid spacing on a smooth front);
- ``front_gap`` (WS rows): J2 of the WS point minus J2 of LO solved at δ = J1 of that WS
  point, scaled: zero, to solver tolerance, for a WS point on the LO front, independent
  of any grid. Negative would mean LO stopped at a worse local point.

On a nonconvex part of the front WS has no solution (its points jump across it), the LO
trace runs on, and ``dist`` of those LO points is the size of the dent.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bench.serialize import write_csv
from bench.theorem1 import j2_minimiser_span
from problems.problem import MOMPCProblem
from problems.ocp import Guess, Scalarization
from solvers import Solver, guarded_solve

COLUMNS = ("trace", "scenario", "solver", "horizon", "epsilon", "nu", "alpha", "J1", "J2",
           "success", "status", "dist", "J2_lo_at_J1", "front_gap")


def lo_trace(problem: MOMPCProblem, solver: Solver, epsilons: np.ndarray, xi: np.ndarray | None = None) -> list[dict]:
    """LO (18) for each ε: stage 2 started from the stage-1 solution, as in the closed loop."""
    z0, P, cold = problem.start(xi)
    r1 = guarded_solve(solver, problem.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    rows = []
    for eps in epsilons:
        delta = float(r1.J[0]) + float(eps)
        r = guarded_solve(solver, problem.ocp, z0, P, Scalarization((0.0, 1.0), ((0, delta),)), Guess(r1.Z, r1.U))
        nu = float(r.nu[0]) if len(r.nu) else math.nan
        rows.append(_row("lo", problem, solver, r, r1.success and r.success, epsilon=float(eps), nu=nu,
                         alpha=nu / (1 + nu)))
    return rows


def ws_trace(problem: MOMPCProblem, solver: Solver, alphas: np.ndarray, xi: np.ndarray | None = None) -> list[dict]:
    """WS (21) from a cold start for each α."""
    z0, P, cold = problem.start(xi)
    rows = []
    for a in alphas:
        r = guarded_solve(solver, problem.ocp, z0, P, Scalarization((float(a), 1.0 - float(a))), cold)
        rows.append(_row("ws", problem, solver, r, r.success, alpha=float(a)))
    return rows


def _row(trace: str, problem: MOMPCProblem, solver: Solver, r, success: bool, **kw) -> dict:
    row = dict.fromkeys(COLUMNS, math.nan)
    row.update(trace=trace, scenario=problem.scenario.name, solver=getattr(solver, "name", "?"),
               horizon=problem.ocp.N, J1=float(r.J[0]), J2=float(r.J[1]), success=bool(success),
               status=r.status, **kw)
    return row


def polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of each point to the polyline through ``line`` (rows in order)."""
    if len(line) == 1:
        return np.linalg.norm(points - line[0], axis=1)
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.einsum("pij,ij->pi", points[:, None, :] - a[None], ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    near = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None, :] - near, axis=2), axis=1)


def trace_distances(rows: list[dict]) -> None:
    """Fill ``dist``: each successful point's scaled distance to the other trace's polyline."""
    ok = [r for r in rows if r["success"] and np.isfinite(r["J1"]) and np.isfinite(r["J2"])]
    if not ok:
        return
    pts = np.array([[r["J1"], r["J2"]] for r in ok])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    scale = np.where(hi > lo, hi - lo, 1.0)
    for trace, other in (("lo", "ws"), ("ws", "lo")):
        mine = [r for r in ok if r["trace"] == trace]
        line = np.array(sorted(((r["J1"] - lo[0]) / scale[0], (r["J2"] - lo[1]) / scale[1])
                               for r in ok if r["trace"] == other))
        if not mine or not len(line):
            continue
        d = polyline_distance(np.array([[(r["J1"] - lo[0]) / scale[0], (r["J2"] - lo[1]) / scale[1]] for r in mine]), line)
        for r, v in zip(mine, d):
            r["dist"] = float(v)


def front_gaps(problem: MOMPCProblem, solver: Solver, rows: list[dict], xi: np.ndarray | None = None) -> None:
    """Fill ``J2_lo_at_J1`` and ``front_gap`` of the WS rows: LO solved at δ = J1 of each WS point."""
    z0, P, cold = problem.start(xi)
    r1 = guarded_solve(solver, problem.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    J2s = [r["J2"] for r in rows if r["success"]]
    j2_scale = max(max(J2s) - min(J2s), 1e-300) if J2s else 1.0
    for r in rows:
        if r["trace"] != "ws" or not r["success"]:
            continue
        # Started like the LO trace, from stage 1, so that it does not simply stay at the WS point.
        lo = guarded_solve(solver, problem.ocp, z0, P, Scalarization((0.0, 1.0), ((0, max(r["J1"], float(r1.J[0]))),)),
                        Guess(r1.Z, r1.U))
        if lo.success:
            r["J2_lo_at_J1"] = float(lo.J[1])
            r["front_gap"] = float((r["J2"] - lo.J[1]) / j2_scale)


def pareto_study(problem: MOMPCProblem, solver: Solver, n_lo: int = 15, n_ws: int = 15,
                 epsilons: np.ndarray | None = None, alphas: np.ndarray | None = None,
                 xi: np.ndarray | None = None) -> tuple[list[dict], dict]:
    """Both traces with their distances, and a summary (the agreement numbers)."""
    if epsilons is None:
        span = j2_minimiser_span(problem, solver, xi)["span"]
        if span is None or span <= 0:
            raise ValueError(f"no J1 span between the minimisers of J1 and J2 ({span}); pass epsilons")
        epsilons = np.concatenate([[0.0], np.geomspace(1e-4 * span, 1.5 * span, n_lo - 1)])
    rows = lo_trace(problem, solver, np.asarray(epsilons, dtype=float), xi)
    alphas = np.linspace(0.0, 1.0, n_ws) if alphas is None else alphas
    rows += ws_trace(problem, solver, np.asarray(alphas, dtype=float), xi)
    trace_distances(rows)
    front_gaps(problem, solver, rows, xi)
    return rows, summarize_front(rows)


def summarize_front(rows: list[dict]) -> dict:
    """The agreement of the two traces: largest and median scaled distances and front gaps."""

    def stats(values: list[float], prefix: str) -> dict:
        v = np.array([x for x in values if np.isfinite(x)])
        return {f"{prefix}_max": float(np.max(np.abs(v))) if v.size else None,
                f"{prefix}_median": float(np.median(np.abs(v))) if v.size else None}

    ws = [r for r in rows if r["trace"] == "ws"]
    lo = [r for r in rows if r["trace"] == "lo"]
    return {
        "n_lo": len(lo), "n_ws": len(ws),
        "failed_lo": sum(not r["success"] for r in lo), "failed_ws": sum(not r["success"] for r in ws),
        **stats([r["dist"] for r in ws], "ws_to_lo_dist"), **stats([r["dist"] for r in lo], "lo_to_ws_dist"),
        **stats([r["front_gap"] for r in ws], "front_gap"),
    }


def write_pareto_csv(rows: list[dict], path: str | Path) -> None:
    """The Pareto result file (docs/validation.md): one row per solved point, NaN as empty."""
    write_csv(path, COLUMNS, rows)
