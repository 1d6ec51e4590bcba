"""Closed-loop quality metrics, computed in one place for every report.

Everything is computed from a trajectory table (a closed loop's own, or trajectory.csv
read back) and the run's settings (a dict, as in run.json), so that a report that reads
only result files gets the same numbers as the run itself: a log's metrics and
:func:`metrics_from_files` (a run directory) both go through :func:`metrics_from_table`.
Definitions and thresholds: docs/validation.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path as FsPath
from typing import Any, Callable, Sequence

import numpy as np
import pandas as pd

from reports.read import RUN, TRAJECTORY, read_json, read_table, true_mask

CONVERGED_M = 0.05  # path error below which the vehicle counts as on the path [m]
SURGE_TOL_MPS = 0.05  # |u − u_r| below which the surge counts as settled [m/s]
BOUND_TOL = 1e-9  # input-bound violation (relative to max(1, |bound|)) still counted as within bounds
# How a closed loop ended: "completed", or the guard that ended it (the status word of its last step).
RUN_STATUSES = ("completed", "non_finite", "bound_violation", "diverged")
MONOTONE_RTOL = 1e-6  # J_{k+1} > J_k + rtol · max(1, |J_k|) counts as an increase


# -- arrays ---------------------------------------------------------------------------
def settling_time(t: np.ndarray, err: np.ndarray, threshold: float) -> float | None:
    """First time after which ``err`` stays below ``threshold`` (NaN counts as above; None: never)."""
    above = np.nonzero(~(err < threshold))[0]
    if above.size == 0:
        return float(t[0])
    if above[-1] == len(err) - 1:
        return None
    return float(t[above[-1] + 1])


def trapezoid(t: np.ndarray, values: np.ndarray) -> float:
    """∫ values dt by the trapezoidal rule."""
    return float(np.sum(0.5 * (values[1:] + values[:-1]) * np.diff(t)))


@dataclass
class MonotonicityReport:
    """How far a sequence is from non-increasing (the one definition of "an increase")."""

    n: int  # finite values compared
    skipped: int  # non-finite values (failed steps)
    violations: int  # increases beyond rtol · max(1, |J_prev|)
    largest_increase: float  # max over k of J_k − J_prev (≤ 0 when the sequence decreases throughout)
    largest_relative_increase: float  # the same over max(1, |J_prev|)
    first_violation: int | None  # index in the input sequence
    rtol: float

    @property
    def holds(self) -> bool:
        return self.violations == 0

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "holds": self.holds}


def monotonicity(values: Sequence[float] | np.ndarray, rtol: float = MONOTONE_RTOL) -> MonotonicityReport:
    """Check J_k ≤ J_prev + rtol · max(1, |J_prev|) for consecutive finite values (NaN skipped)."""
    J = np.asarray(values, dtype=float).ravel()
    idx = np.nonzero(np.isfinite(J))[0]
    steps = J[idx[1:]] - J[idx[:-1]]
    scale = np.maximum(1.0, np.abs(J[idx[:-1]]))
    bad = steps > rtol * scale
    return MonotonicityReport(
        n=len(idx), skipped=len(J) - len(idx), violations=int(np.sum(bad)),
        largest_increase=float(np.max(steps, initial=-np.inf)),
        largest_relative_increase=float(np.max(steps / scale, initial=-np.inf)),
        first_violation=int(idx[1:][bad][0]) if np.any(bad) else None, rtol=rtol,
    )


def _stat(values: np.ndarray, fn) -> float | None:
    values = values[np.isfinite(values)]
    return float(fn(values)) if values.size else None


def _finite(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


# -- tables ---------------------------------------------------------------------------
def _col(df: pd.DataFrame, name: str) -> np.ndarray:
    if name not in df:
        return np.full(len(df), np.nan)
    return pd.to_numeric(df[name], errors="coerce").to_numpy(dtype=float)


def path_point_function(path_spec: dict) -> Callable[[float], np.ndarray]:
    """p(s) of a run.json ``path`` entry."""
    from problems.paths import make_path, path_function  # only needed when reading result files

    fun = path_function(make_path(dict(path_spec)))
    return lambda s: np.asarray(fun(s)[0]).ravel()


def path_error_column(df: pd.DataFrame, path_point: Callable[[float], np.ndarray]) -> np.ndarray:
    """‖(x, y) − p(s)‖ per row [m] (NaN where the state is not finite)."""
    x, y, s = _col(df, "x"), _col(df, "y"), _col(df, "s")
    err = np.full(len(df), np.nan)
    for k in np.nonzero(np.isfinite(x) & np.isfinite(y) & np.isfinite(s))[0]:
        err[k] = float(np.linalg.norm(np.array([x[k], y[k]]) - path_point(s[k])))
    return err


def metrics_from_table(df: pd.DataFrame, run_meta: dict, path_point: Callable[[float], np.ndarray] | None = None) -> dict:
    """All closed-loop metrics from a trajectory table and the run's settings.

    ``run_meta`` needs ``u_ref``, ``force_max``, ``vs_min``, ``vs_max`` (bounds of the ``vs``
    column), ``switches.path_dynamics`` and, unless ``path_point`` is given, ``path``.
    Row k holds the state at t_k and the input applied on [t_k, t_k+1); the last row is a
    state only.
    """
    path_point = path_point or path_point_function(run_meta["path"])
    t = _col(df, "t")
    err = path_error_column(df, path_point)
    applied = slice(0, len(df) - 1)
    dt = np.diff(t)
    success = true_mask(df["success"])[applied] if "success" in df else np.zeros(len(df) - 1, bool)
    forces = np.column_stack([_col(df, c)[applied] for c in ("Fu", "Fv", "Fr")])
    second = run_meta.get("switches", {}).get("path_dynamics") == "second-order"
    # The path speed: the input v_s under (10), the state ṡ under (39).
    speed = _col(df, "sdot") if second else _col(df, "vs")[applied]
    times = _col(df, "solve_time_s")[applied]
    u = _col(df, "u")
    u_ref = float(run_meta["u_ref"])
    second_half = t >= t[-1] / 2

    # Inputs against their bounds, relative to max(1, |bound|), as bench.claims does.
    fmax = np.asarray(run_meta["force_max"], dtype=float)
    U = np.column_stack([forces, _col(df, "vs")[applied]])
    ub = np.concatenate([fmax, [float(run_meta["vs_max"])]])
    lb = np.concatenate([-fmax, [float(run_meta["vs_min"])]])
    over = np.maximum((U - ub) / np.maximum(1.0, np.abs(ub)), (lb - U) / np.maximum(1.0, np.abs(lb)))
    violation = _stat(over.ravel(), lambda v: max(0.0, np.max(v)))

    t_conv = settling_time(t, err, CONVERGED_M)
    after = t >= t_conv if t_conv is not None else np.zeros(len(t), dtype=bool)
    surge_err = u - u_ref
    J1, J2, J1s = (_col(df, c)[applied] for c in ("J1", "J2", "J1_star"))
    iters = _col(df, "iterations")[applied]
    mono = monotonicity(J1s) if np.isfinite(J1s).any() else None
    k_max = int(np.nanargmax(J2)) if np.isfinite(J2).any() else None

    def last(v: np.ndarray) -> float | None:
        return _finite(v[-1]) if v.size else None

    def first(v: np.ndarray) -> float | None:
        return _finite(v[0]) if v.size else None

    ending = str(df["status"].iloc[-2]).split(":")[0] if len(df) > 1 and "status" in df else ""
    return {
        # The summary.json fields of docs/formats.md (unchanged).
        "run_status": ending if ending in RUN_STATUSES else "completed",
        "steps": int(len(df) - 1),
        "failed_steps": int(np.sum(~success)),
        "final_path_error": float(err[-1]),
        "rms_path_error_second_half": float(np.sqrt(np.mean(err[second_half] ** 2))),
        "mean_surge_last_5s": float(np.mean(u[t >= t[-1] - 5.0])),
        "max_abs_force": _stat(np.abs(forces).ravel(), np.max),
        "min_vs": _stat(speed, np.min),
        "median_solve_time_s": _stat(times, np.median),
        "p95_solve_time_s": _stat(times, lambda v: np.percentile(v, 95)),
        "max_solve_time_s": _stat(times, np.max),
        # Convergence and quality (docs/validation.md).
        "converged_threshold_m": CONVERGED_M,
        "convergence_time_s": t_conv,
        "integrated_path_error": _finite(trapezoid(t, err)),
        "rms_path_error_after_transient": _finite(np.sqrt(np.mean(err[after] ** 2))) if after.any() else None,
        "max_path_error_after_transient": _finite(np.max(err[after])) if after.any() else None,
        "surge_tol_mps": SURGE_TOL_MPS,
        "surge_settling_time_s": settling_time(t, np.abs(surge_err), SURGE_TOL_MPS),
        "rms_surge_error_after_transient": _finite(np.sqrt(np.mean(surge_err[after] ** 2))) if after.any() else None,
        "max_abs_surge_error_after_transient": _finite(np.max(np.abs(surge_err[after]))) if after.any() else None,
        "control_effort": _finite(np.nansum(np.sum(forces ** 2, axis=1) * dt)),
        "max_constraint_violation": violation,
        "inputs_within_bounds": bool(violation is not None and violation <= BOUND_TOL),
        "failed_fraction": float(np.mean(~success)) if success.size else None,
        "J1_first": first(J1), "J1_final": last(J1),
        "J2_first": first(J2), "J2_final": last(J2),
        "J2_max": _finite(J2[k_max]) if k_max is not None else None,
        "J2_max_time_s": float(t[k_max]) if k_max is not None else None,
        "J1_star_first": first(J1s), "J1_star_final": last(J1s),
        "J1_star_increases": mono.violations if mono else None,
        "J1_star_largest_increase": (max(0.0, mono.largest_relative_increase) if mono.violations else 0.0) if mono else None,
        "mean_solve_time_s": _stat(times, np.mean),
        "total_solve_time_s": _stat(times, np.sum),
        "mean_iterations": _stat(iters, np.mean),
        "max_iterations": _stat(iters, np.max),
    }


def read_run(run_dir: str | FsPath) -> tuple[pd.DataFrame, dict]:
    """trajectory.csv and run.json of a run directory, through the reports' typed reader."""
    run_dir = FsPath(run_dir)
    return read_table(run_dir / "trajectory.csv", TRAJECTORY), read_json(run_dir / "run.json", RUN)


def metrics_from_files(run_dir: str | FsPath) -> dict:
    """The metrics of a run from its result files alone."""
    return metrics_from_table(*read_run(run_dir))
