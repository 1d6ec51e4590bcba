"""Remark 2 figure from a Pareto result file (bench/pareto.py, format in docs/validation.md).

Left: the LO trace (ε sweep) and the WS trace (α sweep) in the (J1, J2) plane, one
Pareto front. Right: the map ε ↦ α = ν/(1+ν) of the LO trace. Failed solves are red
crosses. Reads the CSV only; imports nothing from ``problems``, ``solvers`` or ``bench``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from reports.outpaths import save_figure  # noqa: E402
from reports.read import PARETO, read_table  # noqa: E402


def load_pareto(csv_path: str | Path) -> pd.DataFrame:
    """The Pareto CSV through the typed reader, ``success`` as plain booleans (every row has one)."""
    df = read_table(csv_path, PARETO)  # PARETO.not_null: every row has its success flag
    df["success"] = df["success"].astype(bool)
    return df


def plot_pareto(csv_path: str | Path, out_png: str | Path) -> Path:
    """Draw both traces and the ε ↦ α map; returns the PNG path."""
    df = load_pareto(csv_path)
    lo = df[(df.trace == "lo") & df.success].sort_values("epsilon")
    ws = df[(df.trace == "ws") & df.success].sort_values("alpha")
    bad = df[~df.success]
    fig, (ax, ax_map) = plt.subplots(1, 2, figsize=(11, 4.5))
    ax.plot(lo.J1, lo.J2, "-o", ms=4, label="LO, sweep of ε")
    ax.plot(ws.J1, ws.J2, "s", ms=7, mfc="none", label="WS, sweep of α")
    if len(bad):
        ax.plot(bad.J1, bad.J2, "rx", label="failed solve")
    # α = 1 minimises J1 alone: only weakly Pareto, its J2 is not minimised.
    inner = ws[ws.alpha < 1].front_gap
    gap = np.nanmax(np.abs(inner)) if inner.notna().any() else float("nan")
    ax.set(xlabel="J1", ylabel="J2", title=f"Pareto front (max WS front gap, α < 1: {gap:.1e})")
    ax.legend()
    pos = lo[lo.epsilon > 0]
    ax_map.semilogx(pos.epsilon, pos.alpha, "-o", ms=4, label="α = ν/(1+ν)")
    ax_map.set(xlabel="ε", ylabel="α", ylim=(-0.05, 1.05), title="LO: ε ↦ ν ↦ α")
    ax_map.legend()
    if len(df):
        meta = df.iloc[0]
        fig.suptitle(f"{meta.scenario}, {meta.solver}, N = {meta.horizon}")
    fig.tight_layout()
    return save_figure(fig, out_png, dpi=120)
