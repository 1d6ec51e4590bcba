"""Closed-loop quality metrics, computed in one place for every report."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from bench.closed_loop import ClosedLoopLog


def path_errors(log: "ClosedLoopLog") -> np.ndarray:
    """‖(x, y) − p(s)‖ at every logged time."""
    pb = log.problem
    return np.array([
        np.hypot(r["x"] - p[0], r["y"] - p[1]) if np.isfinite(r["s"]) else np.nan
        for r in log.rows for p in [pb.path_point(r["s"]) if np.isfinite(r["s"]) else (np.nan, np.nan)]
    ])


def summarize(log: "ClosedLoopLog") -> dict:
    """The summary.json fields (docs/formats.md)."""
    t = log.column("t")
    err = path_errors(log)
    applied = log.rows[:-1]
    forces = np.array([[r["Fu"], r["Fv"], r["Fr"]] for r in applied], dtype=float).reshape(-1, 3)
    # The path speed: the input v_s under (10), the state ṡ under (39).
    second = log.problem.scenario.conventions.path_dynamics == "second-order"
    vs = log.column("sdot") if second else log.column("vs")[:-1]
    times = log.column("solve_time_s")[:-1]
    T = t[-1]
    second_half = t >= T / 2
    last5 = t >= T - 5.0

    def stat(values: np.ndarray, fn) -> float | None:
        values = values[np.isfinite(values)]
        return float(fn(values)) if values.size else None

    return {
        "steps": len(applied),
        "failed_steps": int(sum(not r["success"] for r in applied)),
        "final_path_error": float(err[-1]),
        "rms_path_error_second_half": float(np.sqrt(np.mean(err[second_half] ** 2))),
        "mean_surge_last_5s": float(np.mean(log.column("u")[last5])),
        "max_abs_force": stat(np.abs(forces).ravel(), np.max),
        "min_vs": stat(vs, np.min),
        "median_solve_time_s": stat(times, np.median),
        "p95_solve_time_s": stat(times, lambda v: np.percentile(v, 95)),
        "max_solve_time_s": stat(times, np.max),
    }
