"""Closed-loop quality metrics, computed in one place for every report."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from bench.closed_loop import ClosedLoopLog


def path_errors(log: "ClosedLoopLog") -> np.ndarray:
    """‖(x, y) − p(s)‖ at every logged time (NaN where the state is not finite)."""
    errors = []
    for r in log.rows:
        xy = np.array([r["x"], r["y"]])
        finite = np.isfinite(r["s"]) and np.all(np.isfinite(xy))
        errors.append(float(np.linalg.norm(xy - log.problem.path_point(r["s"]))) if finite else np.nan)
    return np.array(errors)


def convergence_time(log: "ClosedLoopLog", threshold: float) -> float | None:
    """First time after which the path error stays below ``threshold`` (None: never)."""
    err = path_errors(log)
    t = log.column("t")
    above = np.nonzero(~(err < threshold))[0]
    if above.size == 0:
        return float(t[0])
    if above[-1] == len(err) - 1:
        return None
    return float(t[above[-1] + 1])


def integrated_path_error(log: "ClosedLoopLog") -> float:
    """∫ ‖(x, y) − p(s)‖ dt over the run [m·s] (trapezoidal rule)."""
    err, t = path_errors(log), log.column("t")
    return float(np.sum(0.5 * (err[1:] + err[:-1]) * np.diff(t)))


def mean_surge_last(log: "ClosedLoopLog", seconds: float = 5.0) -> float:
    """Mean surge velocity u over the last ``seconds`` of the run [m/s]."""
    t = log.column("t")
    return float(np.mean(log.column("u")[t >= t[-1] - seconds]))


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
    second_half = t >= t[-1] / 2

    def stat(values: np.ndarray, fn) -> float | None:
        values = values[np.isfinite(values)]
        return float(fn(values)) if values.size else None

    return {
        "steps": len(applied),
        "failed_steps": int(sum(not r["success"] for r in applied)),
        "final_path_error": float(err[-1]),
        "rms_path_error_second_half": float(np.sqrt(np.mean(err[second_half] ** 2))),
        "mean_surge_last_5s": mean_surge_last(log, 5.0),
        "max_abs_force": stat(np.abs(forces).ravel(), np.max),
        "min_vs": stat(vs, np.min),
        "median_solve_time_s": stat(times, np.median),
        "p95_solve_time_s": stat(times, lambda v: np.percentile(v, 95)),
        "max_solve_time_s": stat(times, np.max),
    }
