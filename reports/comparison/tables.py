"""The comparison's tables, as DataFrames of numbers (rendering is :mod:`reports.comparison.page`).

Statistics:
* success rate: successful steps (or single solves) over all of them;
* shifted geometric mean of the per-step solve time, shift 1 ms, over every step
  (failed steps at their measured time): exp(mean(log(t + s))) − s;
* real-time violations: steps whose solve time exceeds the sampling period dt;
* QP solver: where a run's trajectory has the stat ``qp_solver_s`` (the time inside the QP solver's own
  calls, docs/formats.md), its median per step and the median per step of its share of the solve time;
  the rest of a step is the backend's own work around the QP solver;
* speed-up: the reference backend's median over the backend's, same scenario (closed loops)
  or same benchmark group and file; the reference is the run whose run.json
  ``backend_record`` says ``"reference": true`` (the benchmark whose ``extra_info`` does),
  never guessed from a name: without such a record the speed-up is missing.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import pandas as pd

from reports.comparison.data import Results
from reports.read import true_mask
from reports.runs import Run

SHIFT_S = 1e-3  # shift of the geometric mean of solve times [s]


def shifted_geometric_mean(values: Sequence[float], shift: float = SHIFT_S) -> float:
    """exp(mean(log(v + shift))) − shift over the finite values (NaN if none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan
    if np.any(v < 0):
        raise ValueError("shifted geometric mean of negative times")
    return float(np.exp(np.mean(np.log(v + shift))) - shift)


def _floats(col: pd.Series) -> np.ndarray:
    return col.to_numpy(dtype=float, na_value=np.nan)


def _stat(fn: Any, v: np.ndarray, *args: Any) -> float:
    return float(fn(v, *args)) if np.isfinite(v).any() else math.nan


def _run_row(run: Run) -> dict[str, Any]:
    traj = run.traj.iloc[:-1] if len(run.traj) > 1 else run.traj  # the last row holds no step
    times = _floats(traj["solve_time_s"])
    ok = true_mask(traj["success"])
    dt = float(run.meta.get("dt") or math.nan)
    inner = _floats(traj["stat_qp_solver_s"]) if "stat_qp_solver_s" in traj else np.full(len(traj), math.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = inner / times
    s = run.summary
    return {
        "scenario": run.scenario, "solver": run.config_label, "reference": run.is_reference,
        "steps": len(traj), "success_rate": float(ok.mean()) if len(ok) else math.nan,
        "failed_steps": int((~ok).sum()),
        "sgm_ms": 1e3 * shifted_geometric_mean(times),
        "median_ms": 1e3 * _stat(np.nanmedian, times), "p95_ms": 1e3 * _stat(np.nanpercentile, times, 95),
        "max_ms": 1e3 * _stat(np.nanmax, times),
        "qp_solver_ms": 1e3 * _stat(np.nanmedian, inner), "qp_solver_share": _stat(np.nanmedian, share),
        "median_iterations": _stat(np.nanmedian, _floats(traj["iterations"])) if "iterations" in traj else math.nan,
        "rt_violations": int(np.sum(times > dt)) if np.isfinite(dt) else 0,
        "rms_path_error_m": s.get("rms_path_error_second_half"), "final_path_error_m": s.get("final_path_error"),
        "mean_surge_last_5s": s.get("mean_surge_last_5s"), "convergence_time_s": s.get("convergence_time_s"),
        "max_constraint_violation": s.get("max_constraint_violation"), "run_status": s.get("run_status"),
    }


def _ratio(ref: float, value: float) -> float:
    return ref / value if value and value > 0 and math.isfinite(value) else math.nan


def closed_loop_table(res: Results) -> pd.DataFrame:
    """One row per closed-loop run: success, time statistics, quality metrics, speed-up vs the reference."""
    df = pd.DataFrame([_run_row(r) for r in res.runs])
    if df.empty:
        return df
    df["reference"] = df["reference"].astype("boolean")
    ref = df[df["reference"].fillna(False).astype(bool)].groupby("scenario", sort=False)["median_ms"].first()
    df["speedup_vs_reference"] = [_ratio(ref.get(s, math.nan), m) for s, m in zip(df["scenario"], df["median_ms"])]
    return df


def reference_labels(df: pd.DataFrame, by: str = "solver") -> list[str]:
    """The labels of the rows marked as the reference (column ``reference``), in order, once each."""
    if df.empty or "reference" not in df:
        return []
    return list(dict.fromkeys(df.loc[df["reference"].fillna(False).astype(bool), by].astype(str)))


def _first(col: pd.Series) -> Any:
    v = col.dropna()
    return v.iloc[0] if len(v) else math.nan


def _solve_row(g: pd.DataFrame) -> dict[str, Any]:
    gap = pd.Series(np.abs(_floats(g["objective_gap_rel"])))
    kkt = _floats(g["kkt"])
    return {
        "solves": len(g), "success_rate": float(true_mask(g["success"]).mean()),
        "sgm_ms": 1e3 * shifted_geometric_mean(_floats(g["solve_time_s"])),
        "median_iterations": _stat(np.nanmedian, _floats(g["iterations"])) if "iterations" in g else math.nan,
        "median_abs_gap": float(gap.median()) if gap.notna().any() else math.nan,
        "max_abs_gap": float(gap.max()) if gap.notna().any() else math.nan,
        "max_kkt": _stat(np.nanmax, kkt),
        "agree_rate": float(true_mask(g["agrees"]).mean()) if "agrees" in g else math.nan,
        **({"agreement_tol": _first(g["agreement_tol"])} if "agreement_tol" in g else {}),
    }


def solve_table(res: Results) -> pd.DataFrame:
    """One row per (scenario, solver, start) of the solve study."""
    if res.solves is None or res.solves.empty:
        return pd.DataFrame()
    rows = [{"scenario": sc, "solver": so, "start": st, **_solve_row(g)}
            for (sc, so, st), g in res.solves.groupby(["scenario", "solver", "start"], sort=False)]
    return pd.DataFrame(rows)


def theorem1_table(cases: pd.DataFrame) -> pd.DataFrame:
    """The Theorem 1 cases (theorem1*.jsonl, docs/validation.md), one row each."""
    def gap(d: Any) -> Any:
        return d.get("rel_dU") if isinstance(d, dict) else None

    def case(c: pd.Series) -> str:
        if c.get("cq_fails") is True:
            return "ε = 0 (no CQ)"
        return {True: "1 (active)", False: "2 (inactive)"}.get(c.get("active"), "—")

    def col(name: str) -> list[Any]:
        return list(cases[name]) if name in cases else [None] * len(cases)

    return pd.DataFrame({
        "scenario": col("scenario"), "solver": col("backend"), "epsilon": col("epsilon"),
        "case": [case(c) for _, c in cases.iterrows()], "nu": col("nu"), "alpha": col("alpha"),
        "kkt_ws_at_lo": col("kkt_ws_at_lo"), "warm_dU": [gap(d) for d in col("warm")],
        "cold_dU": [gap(d) for d in col("cold")], "all_success": col("all_success"),
    })


def benchmark_table(benchmarks: pd.DataFrame) -> pd.DataFrame:
    """pytest-benchmark medians per group, with the reference's median over each one's in the same group."""
    b = benchmarks.copy()
    b["median_ms"] = b["median_s"].astype(float) * 1e3
    flag = b["extra_reference"] if "extra_reference" in b else pd.Series([None] * len(b), index=b.index)
    b["reference"] = flag.map(lambda v: v if isinstance(v, bool) else None).astype("boolean")
    ref = b[b["reference"].fillna(False).astype(bool)].groupby(["file", "group"])["median_ms"].first()
    b["speedup_vs_reference"] = [_ratio(ref.get((f, g), math.nan), m)
                                 for f, g, m in zip(b["file"], b["group"], b["median_ms"])]
    extra = [c for c in b.columns if c.startswith("extra_") and c != "extra_reference"]
    return b[["group", "solver", "median_ms", "speedup_vs_reference", "rounds", *extra, "reference"]]


def headline_table(closed: pd.DataFrame) -> pd.DataFrame:
    """Per solver, on every scenario it ran: success, shifted geometric mean, speed-up, RMS error."""
    if closed.empty:
        return closed
    cols = ["scenario", "solver", "success_rate", "sgm_ms", "median_ms", "p95_ms", "speedup_vs_reference",
            "rms_path_error_m"]
    return closed[cols].sort_values(["scenario", "sgm_ms"]).reset_index(drop=True)


def slopes_table(scaling: pd.DataFrame, slopes: dict[str, float]) -> pd.DataFrame:
    """Median warm step time [ms] per solver (rows) and horizon (columns), with the fitted slope."""
    wide = scaling.assign(horizon=_floats(scaling["horizon"]), median_step_s=_floats(scaling["median_step_s"]))
    wide = wide.pivot_table(index="solver", columns="horizon", values="median_step_s", sort=False, dropna=False)
    wide = (wide * 1e3).reset_index()
    wide.columns = ["solver"] + [f"N = {int(c)} [ms]" for c in wide.columns[1:]]
    wide["slope"] = [slopes.get(s, math.nan) for s in wide["solver"]]
    return wide
