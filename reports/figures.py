"""Figures of Section VI of Shen, Shi, Buckham (IEEE TCST), drawn from result files only.

Each closed-loop run is a directory holding ``trajectory.csv``, ``path.csv`` and
``run.json`` (see :func:`load_run`).  The functions below make:

* :func:`plot_paths`           -- Fig. 1 / Fig. 4: reference path and the vehicle's (x, y) trajectories.
* :func:`plot_surge`           -- Fig. 2 / Fig. 5: surge velocity u(t) against the desired u_ref.
* :func:`plot_inputs`          -- Fig. 3 / Fig. 6: thrust inputs Fu, Fv, Fr and the path input vs, with bounds.
* :func:`plot_value_functions` -- Fig. 7: value functions J1* and J2 over time (log scale).
* :func:`plot_solve_times`     -- (not in the paper) per-step solve-time distribution of each run.
* :func:`plot_inputs_overlay`, :func:`plot_values_overlay` -- Figs. 3/6 and 7 with several runs overlaid.
* :func:`plot_scaling`         -- (not in the paper) solve time over the horizon N, log-log, fitted slopes.

Steps where the solver failed (``success`` is False) are marked with red crosses on
every plot over time (and on the path plot), so they are not mistaken for good steps.

This module reads result files only; it imports nothing from ``problems``, ``solvers``
or ``bench``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import LogFormatter  # noqa: E402

TRAJECTORY_COLUMNS = (
    "t", "x", "y", "u", "Fu", "Fv", "Fr", "vs", "J1", "J2", "J1_star", "solve_time_s", "success",
)
PATH_COLUMNS = ("s", "x", "y")
RUN_KEYS = ("formulation", "u_ref", "force_max", "vs_min", "vs_max")
_BOUND_SHOWN_MAX = 50.0  # vs bounds of larger magnitude are stated, not drawn
_LAST_ENTRIES = ("start", "failed step")
_OUTSIDE = dict(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
_FAIL_STYLE = dict(marker="x", color="red", linestyle="none", markersize=7, zorder=5)


@dataclass
class Run:
    """One closed-loop run as read from its directory."""

    label: str
    meta: dict[str, Any]
    traj: pd.DataFrame
    path: pd.DataFrame

    @property
    def failed(self) -> np.ndarray:
        """Boolean mask of the trajectory rows whose solve failed."""
        return self.traj["success"].eq(False).to_numpy()


# ---------------------------------------------------------------------------- loading


def _read_csv(file: Path, required: Sequence[str]) -> pd.DataFrame:
    if not file.is_file():
        raise ValueError(f"missing file {file.name} in run directory {file.parent}")
    df = pd.read_csv(file)
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise ValueError(f"{file.name} in {file.parent} lacks column(s): {', '.join(missing)}")
    return df


def _parse_success(col: pd.Series) -> pd.Series:
    """'True'/'False' (or bools) to an object Series of True / False / None (empty cell)."""
    mapping = {"true": True, "false": False, "1": True, "0": False, "1.0": True, "0.0": False}
    return col.map(lambda v: None if pd.isna(v) else mapping.get(str(v).strip().lower())).astype(object)


def load_run(run_dir: str | Path) -> Run:
    """Read ``trajectory.csv``, ``path.csv`` and ``run.json`` of one run directory."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"run directory {run_dir} does not exist")
    meta_file = run_dir / "run.json"
    if not meta_file.is_file():
        raise ValueError(f"missing file run.json in run directory {run_dir}")
    meta = json.loads(meta_file.read_text())
    missing = [k for k in RUN_KEYS if k not in meta]
    if missing:
        raise ValueError(f"run.json in {run_dir} lacks key(s): {', '.join(missing)}")

    traj = _read_csv(run_dir / "trajectory.csv", TRAJECTORY_COLUMNS)
    if traj.empty:
        raise ValueError(f"trajectory.csv in {run_dir} has no rows")
    for c in traj.columns:
        if c not in ("status", "success"):
            traj[c] = pd.to_numeric(traj[c], errors="coerce")
    traj["success"] = _parse_success(traj["success"])

    path = _read_csv(run_dir / "path.csv", PATH_COLUMNS)
    path = path.apply(pd.to_numeric, errors="coerce")

    label = str(meta.get("label") or run_dir.name)
    return Run(label=label, meta=meta, traj=traj, path=path)


# ---------------------------------------------------------------------------- helpers


def _check_runs(runs: Sequence[Run]) -> None:
    if not runs:
        raise ValueError("no runs to plot")


_RUN_COLORS = ("C0", "C1", "C2", "C4", "C5", "C6", "C7", "C8", "C9")  # no red: red marks failures


def _color(i: int) -> str:
    return _RUN_COLORS[i % len(_RUN_COLORS)]


def _save(fig: Figure, out_png: str | Path) -> None:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=120, bbox_inches="tight")
    finally:
        plt.close(fig)


def _mark_failed(ax: Axes, x: np.ndarray, y: np.ndarray, mask: np.ndarray, label: bool) -> bool:
    """Red crosses at the failed steps; returns whether any were drawn."""
    ok = mask & np.isfinite(x) & np.isfinite(y)
    if not ok.any():
        return False
    ax.plot(x[ok], y[ok], label="failed step" if label else None, **_FAIL_STYLE)
    return True


def _mark_failed_times(ax: Axes, t: np.ndarray, mask: np.ndarray, label: bool) -> bool:
    """Red crosses on the bottom edge of ``ax`` at failed times (for panels without a value)."""
    if not mask.any():
        return False
    ax.plot(t[mask], np.zeros(mask.sum()), transform=ax.get_xaxis_transform(), clip_on=False,
            label="failed step" if label else None, **_FAIL_STYLE)
    return True


def _legend(ax: Axes, **kw: Any) -> None:
    """Legend if there is more than one entry, with the marker entries ("failed step", ...) last."""
    handles, labels = ax.get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: labels[i] in _LAST_ENTRIES)
    if len(handles) > 1:
        ax.legend([handles[i] for i in order], [labels[i] for i in order], **kw)


def _steps(v: np.ndarray) -> np.ndarray:
    """Held input values for a steps-post plot: the empty last row repeats the last input."""
    v = v.copy()
    if len(v) > 1 and np.isnan(v[-1]):
        v[-1] = v[-2]
    return v


# ---------------------------------------------------------------------------- figures


def plot_paths(runs: list[Run], out_png: str | Path, title: str) -> None:
    """Fig. 1 / Fig. 4: the reference path (dashed black) and each run's (x, y) trajectory."""
    _check_runs(runs)
    fig, ax = plt.subplots(figsize=(7, 5))
    longest = max(runs, key=lambda r: np.ptp(r.path["s"].to_numpy()) if len(r.path) else 0.0)
    ax.plot(longest.path["x"], longest.path["y"], "k--", lw=1.2, label="reference path")
    any_failed = False
    for i, run in enumerate(runs):
        x, y = run.traj["x"].to_numpy(), run.traj["y"].to_numpy()
        ax.plot(x, y, color=_color(i), lw=1.5, label=run.label)
        start = np.flatnonzero(np.isfinite(x) & np.isfinite(y))
        if start.size:
            ax.plot(x[start[0]], y[start[0]], "o", color=_color(i), mfc="white", mew=1.5, zorder=4)
        any_failed |= _mark_failed(ax, x, y, run.failed, label=not any_failed)
    ax.plot([], [], "o", color="gray", mfc="white", mew=1.5, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    _legend(ax, **_OUTSIDE)
    _save(fig, out_png)


def plot_surge(runs: list[Run], out_png: str | Path, title: str) -> None:
    """Fig. 2 / Fig. 5: surge velocity u(t) of each run, with u_ref as a horizontal line."""
    _check_runs(runs)
    fig, ax = plt.subplots(figsize=(8, 4))
    any_failed = False
    for i, run in enumerate(runs):
        t, u = run.traj["t"].to_numpy(), run.traj["u"].to_numpy()
        ax.plot(t, u, color=_color(i), lw=1.5, label=run.label)
        any_failed |= _mark_failed(ax, t, u, run.failed, label=not any_failed)
    u_refs = sorted({float(r.meta["u_ref"]) for r in runs if r.meta.get("u_ref") is not None})
    for j, u_ref in enumerate(u_refs):
        name = "$u_{ref}$" if len(u_refs) == 1 else f"$u_{{ref}}$ = {u_ref:g} m/s"
        ax.axhline(u_ref, color="k", ls="--", lw=1.0, alpha=0.8 - 0.2 * (j % 3), label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("surge velocity u [m/s]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    _legend(ax, fontsize="small", **_OUTSIDE)
    _save(fig, out_png)


def plot_inputs(run: Run, out_png: str | Path, title: str) -> None:
    """Fig. 3 / Fig. 6: Fu, Fv, Fr and the path input vs over time, as held steps, with bounds."""
    fmax = [float(f) for f in run.meta["force_max"]]
    if len(fmax) != 3:
        raise ValueError(f"run.json force_max must have 3 entries, got {len(fmax)}")
    panels = [
        ("Fu", "$F_u$ [N]", (-fmax[0], fmax[0])),
        ("Fv", "$F_v$ [N]", (-fmax[1], fmax[1])),
        ("Fr", r"$F_r$ [N$\cdot$m]", (-fmax[2], fmax[2])),
        ("vs", "$v_s$ [m/s]", (run.meta["vs_min"], run.meta["vs_max"])),
    ]
    t = run.traj["t"].to_numpy()
    failed = run.failed
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9.5, 8.5))
    for k, (ax, (col, ylabel, bounds)) in enumerate(zip(axes, panels)):
        v = _steps(run.traj[col].to_numpy())
        ax.plot(t, v, drawstyle="steps-post", color="C0", lw=1.3, label="input (held on $[t_k, t_{k+1})$)")
        hidden = []
        shown = False
        for b in bounds:
            if b is None or not np.isfinite(float(b)):
                continue
            if col == "vs" and abs(float(b)) > _BOUND_SHOWN_MAX:
                hidden.append(f"{float(b):g}")
                continue
            ax.axhline(float(b), color="k", ls="--", lw=0.9, label=None if shown else "bound")
            shown = True
        if not _mark_failed(ax, t, v, failed, label=True):
            _mark_failed_times(ax, t, failed, label=True)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        if hidden:
            ax.set_title(f"bound(s) {', '.join(hidden)} m/s not drawn (off scale)", fontsize="small", loc="right")
    entries: dict[str, Any] = {}
    for ax in axes:  # one legend for all panels: the union of their entries
        for h, lab in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(lab, h)
    labels = sorted(entries, key=lambda lab: lab in _LAST_ENTRIES)
    axes[0].legend([entries[lab] for lab in labels], labels, fontsize="small", **_OUTSIDE)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.align_ylabels(axes)
    fig.tight_layout()
    _save(fig, out_png)


def _positive(v: np.ndarray) -> np.ndarray:
    """Values for a log axis: non-positive and empty cells become NaN."""
    v = v.astype(float).copy()
    v[~(v > 0)] = np.nan
    return v


def plot_value_functions(run: Run, out_png: str | Path, title: str) -> None:
    """Fig. 7: J1* and J2 of the applied plans over time, on log y-axes (two panels)."""
    traj = run.traj
    t = traj["t"].to_numpy()
    j1_star = traj["J1_star"].to_numpy(dtype=float)
    use_star = np.isfinite(j1_star).any()
    j1 = j1_star if use_star else traj["J1"].to_numpy(dtype=float)
    is_lo = str(run.meta.get("formulation", "")).lower() == "lo"
    names = (
        ("$J_1^*$ (stage 1)" if use_star else "$J_1$", "path-following cost"),
        ("$J_2^*$ (stage 2)" if is_lo else "$J_2$", "speed-assignment cost"),
    )
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(9.5, 6))
    for ax, v, (name, what), color in zip(axes, (j1, traj["J2"].to_numpy(dtype=float)), names, ("C0", "C1")):
        vp = _positive(v)
        if np.isfinite(vp).any():
            ax.semilogy(t, vp, color=color, lw=1.4, marker=".", ms=3, label=name)
            if not _mark_failed(ax, t, vp, run.failed, label=True):
                _mark_failed_times(ax, t, run.failed, label=True)
        else:
            ax.set_yscale("log")
            ax.text(0.5, 0.5, f"no positive values of {name}", transform=ax.transAxes, ha="center", va="center")
            _mark_failed_times(ax, t, run.failed, label=True)
        ax.set_ylabel(f"{name} [-]\n({what})")
        ax.grid(True, which="both", alpha=0.3)
        _legend(ax, fontsize="small", **_OUTSIDE)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.align_ylabels(axes)
    fig.tight_layout()
    _save(fig, out_png)


def plot_solve_times(runs: list[Run], out_png: str | Path, title: str) -> None:
    """Per-step solve-time distribution of each run (box plot, ms, log scale); failed steps in red."""
    _check_runs(runs)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(runs) + 3.0), 4.5))
    data, ticks = [], []
    for run in runs:
        ms = run.traj["solve_time_s"].to_numpy(dtype=float) * 1e3
        keep = np.isfinite(ms) & (ms > 0)
        data.append(ms[keep] if keep.any() else np.array([np.nan]))
        n_fail = int((run.failed & keep).sum())
        ticks.append(f"{run.label}\n(n={int(keep.sum())}, failed={n_fail})")
    positions = np.arange(1, len(runs) + 1)
    ax.boxplot(data, positions=positions, widths=0.5, whis=(0, 100), showmeans=True,
               medianprops=dict(color="C1"), meanprops=dict(marker="^", markerfacecolor="C2", markeredgecolor="C2"))
    any_failed = False
    for p, run in zip(positions, runs):
        ms = run.traj["solve_time_s"].to_numpy(dtype=float) * 1e3
        any_failed |= _mark_failed(ax, np.full(len(ms), float(p)), _positive(ms), run.failed, label=not any_failed)
    ax.plot([], [], color="k", lw=1.0, label="box: quartiles\nwhiskers: min, max")
    ax.plot([], [], color="C1", label="median")
    ax.plot([], [], "^", color="C2", label="mean")
    if any(np.isfinite(d).any() for d in data):
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(LogFormatter(labelOnlyBase=False))
        ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False, minor_thresholds=(2, 0.5)))
    ax.set_xticks(positions, ticks, fontsize="small")
    ax.set_ylabel("solve time per step [ms]")
    ax.set_title(title)
    ax.grid(True, axis="y", which="both", alpha=0.3)
    _legend(ax, fontsize="small", **_OUTSIDE)
    _save(fig, out_png)


def plot_inputs_overlay(runs: list[Run], out_png: str | Path, title: str) -> None:
    """Fig. 3 / Fig. 6 for several runs: each input of each run as held steps, with the bounds."""
    _check_runs(runs)
    meta = runs[0].meta
    fmax = [float(f) for f in meta["force_max"]]
    panels = [("Fu", "$F_u$ [N]", (-fmax[0], fmax[0])), ("Fv", "$F_v$ [N]", (-fmax[1], fmax[1])),
              ("Fr", r"$F_r$ [N$\cdot$m]", (-fmax[2], fmax[2])), ("vs", "$v_s$ [m/s]", (meta["vs_min"], meta["vs_max"]))]
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9.5, 8.5))
    for ax, (col, ylabel, bounds) in zip(axes, panels):
        for i, run in enumerate(runs):
            ax.plot(run.traj["t"], _steps(run.traj[col].to_numpy(dtype=float)), drawstyle="steps-post",
                    color=_color(i), lw=1.1, alpha=0.85, label=run.label)
        shown = [float(b) for b in bounds if b is not None and np.isfinite(float(b))
                 and (col != "vs" or abs(float(b)) <= _BOUND_SHOWN_MAX)]  # far-off vs bounds would flatten the plot
        for j, b in enumerate(shown):
            ax.axhline(b, color="k", ls="--", lw=0.9, label="bound" if j == 0 else None)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    axes[0].legend(handles, labels, fontsize="small", **_OUTSIDE)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.align_ylabels(axes)
    fig.tight_layout()
    _save(fig, out_png)


def plot_values_overlay(runs: list[Run], out_png: str | Path, title: str) -> None:
    """Fig. 7 for several runs: J1 (J1* under LO) and J2 of the applied plans, log y-axes."""
    _check_runs(runs)
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(9.5, 6))
    for i, run in enumerate(runs):
        traj = run.traj
        star = traj["J1_star"].to_numpy(dtype=float)
        j1 = star if np.isfinite(star).any() else traj["J1"].to_numpy(dtype=float)
        for ax, v in zip(axes, (j1, traj["J2"].to_numpy(dtype=float))):
            ax.semilogy(traj["t"], _positive(v), color=_color(i), lw=1.2, label=run.label)
    is_lo = str(runs[0].meta.get("formulation", "")).lower() == "lo"
    axes[0].set_ylabel("$J_1^*$ (stage 1)" if is_lo else "$J_1$")
    axes[1].set_ylabel("$J_2^*$ (stage 2)" if is_lo else "$J_2$")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    _legend(axes[0], fontsize="small", **_OUTSIDE)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    _save(fig, out_png)


def plot_scaling(table: pd.DataFrame, out_png: str | Path, title: str) -> dict[str, float]:
    """Median warm step time over the horizon N per solver, log-log, with fitted slopes.

    ``table`` has columns solver, horizon, median_step_s; returns the slope per solver
    (least squares of log t on log N).
    """
    fig, ax = plt.subplots(figsize=(8, 5))
    slopes: dict[str, float] = {}
    for i, (solver, rows) in enumerate(table.groupby("solver", sort=False)):
        rows = rows.sort_values("horizon")
        ok = rows["median_step_s"].notna() & (rows["median_step_s"] > 0)
        N, t = rows["horizon"][ok].to_numpy(float), rows["median_step_s"][ok].to_numpy(float) * 1e3
        if len(N) >= 2:
            slopes[solver] = float(np.polyfit(np.log(N), np.log(t), 1)[0])
        label = f"{solver} (slope {slopes[solver]:.2f})" if solver in slopes else solver
        ax.loglog(N, t, "o-", color=_color(i), lw=1.3, label=label)
    ax.set_xlabel("horizon N")
    ax.set_ylabel("median solve time per warm step [ms]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax, fontsize="small", **_OUTSIDE)
    _save(fig, out_png)
    return slopes
