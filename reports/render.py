"""Table cells and tables as text: one formatting rule per column, one HTML and one Markdown writer.

:func:`formatted` turns a result table into strings (the per-column rules of
:func:`format_cell`, titles from :data:`COLUMN_TITLES`); :func:`html_table` and
:func:`markdown_table` render such a table with ``DataFrame.to_html`` and
``DataFrame.to_markdown``. Used by the comparison report and the reproduction report.
"""

from __future__ import annotations

import math
import re
from typing import Any, Mapping

import numpy as np
import pandas as pd

COLUMN_TITLES = {
    "scenario": "scenario", "solver": "solver", "start": "start", "steps": "steps", "solves": "solves",
    "success_rate": "success", "failed_steps": "failed", "sgm_ms": "sgm [ms]", "median_ms": "median [ms]",
    "p95_ms": "p95 [ms]", "max_ms": "max [ms]", "qp_solver_ms": "QP solver [ms]", "qp_solver_share": "QP solver share",
    "median_iterations": "iterations (median)",
    "rt_violations": "> dt", "rms_path_error_m": "RMS path error, t ≥ T/2 [m]",
    "final_path_error_m": "final path error [m]", "mean_surge_last_5s": "surge, last 5 s [m/s]",
    "convergence_time_s": "converged at [s]", "max_constraint_violation": "max bound violation",
    "speedup_vs_reference": "speed-up vs reference (median)", "median_abs_gap": "|objective gap| median",
    "max_abs_gap": "|objective gap| max", "rounds": "rounds", "max_kkt": "KKT residual max", "agree_rate": "agrees",
    "agreement_tol": "agreement tol", "horizon": "N", "median_step_s": "median [ms]", "p95_step_s": "p95 [ms]",
    "slope": "slope", "epsilon": "ε", "case": "case", "nu": "ν", "alpha": "α", "kkt_ws_at_lo": "KKT of WS at LO",
    "warm_dU": "warm ΔU", "cold_dU": "cold ΔU", "all_success": "all solves ok", "run_status": "run status",
}
_SCIENTIFIC = ("max_abs_gap", "median_abs_gap", "max_kkt", "max_constraint_violation", "kkt_ws_at_lo", "warm_dU",
               "cold_dU", "agreement_tol")


def _missing(value: Any) -> bool:
    if value is None or value is pd.NA:
        return True
    return isinstance(value, (float, np.floating)) and math.isnan(value)


def format_cell(column: str, value: Any) -> str:
    """The text of one table cell (shared by the HTML and Markdown renderings)."""
    if _missing(value):
        return "—"
    if column in ("success_rate", "agree_rate", "qp_solver_share"):
        return f"{100 * float(value):.1f} %"
    if column in ("median_step_s", "p95_step_s"):
        return f"{1e3 * float(value):.3g}"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if column in ("nu", "alpha"):
            return f"{v:.6g}"
        if column in _SCIENTIFIC or (v != 0 and abs(v) < 1e-3):
            return f"{v:.2e}"
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.3e}"
    return str(value)


def formatted(df: pd.DataFrame, titles: Mapping[str, str] | None = None) -> pd.DataFrame:
    """Every cell as its text (:func:`format_cell`), the columns under their titles (``titles`` first)."""
    names = {**COLUMN_TITLES, **(titles or {})}
    cols = [[format_cell(c, v) for v in df[c].astype(object)] for c in df.columns]
    rows = list(zip(*cols)) if cols else []
    return pd.DataFrame(rows, columns=[names.get(c, c) for c in df.columns])


def plain(df: pd.DataFrame) -> pd.DataFrame:
    """Every cell as plain text: missing → empty, floats by ``:g`` when not integral strings already."""
    def text(v: Any) -> str:
        if _missing(v):
            return ""
        if isinstance(v, (float, np.floating)):
            return f"{float(v):.6g}"
        return str(v)
    return df.astype(object).map(text)


def html_table(cells: pd.DataFrame) -> str:
    """A table of strings as HTML (escaped), one line per row."""
    with pd.option_context("display.max_colwidth", None):
        text = cells.to_html(index=False, border=0, escape=True)
    return re.sub(r">\s+<", "><", text)


def markdown_table(cells: pd.DataFrame) -> str:
    """A table of strings as a Markdown (pipe) table; "|" inside a cell is escaped, newlines become spaces."""
    def esc(s: Any) -> str:
        return str(s).replace("|", "\\|").replace("\r", " ").replace("\n", " ")
    safe = cells.astype(object).map(esc)
    safe.columns = [esc(c) for c in cells.columns]
    lines = safe.to_markdown(index=False, stralign=None, numalign=None, disable_numparse=True).split("\n")
    lines[1] = "|" + "---|" * len(cells.columns)  # tabulate pads the rule to the column widths
    return "\n".join(lines)
