"""Figures of Section VI of Shen, Shi, Buckham (IEEE TCST), drawn from result files only.

Each closed-loop run is a directory holding ``trajectory.csv``, ``path.csv`` and
``run.json`` (:func:`reports.runs.load_run`). One function per figure; each takes one run
or several (overlaid, one colour per run):

* :func:`plot_paths`           -- Fig. 1 / Fig. 4: reference path and the vehicle's (x, y) trajectories.
* :func:`plot_surge`           -- Fig. 2 / Fig. 5: surge velocity u(t) against the desired u_ref.
* :func:`plot_inputs`          -- Fig. 3 / Fig. 6: thrust inputs Fu, Fv, Fr and the path input vs (s̈ under
  the path dynamics (39)), with bounds.
* :func:`plot_value_functions` -- Fig. 7: J1 (J1* under LO) and J2 of the applied plans over time (log scale).
* :func:`plot_solve_times`     -- (not in the paper) per-step solve-time distribution of each run.
* :func:`plot_scaling`         -- (not in the paper) solve time over the horizon N, log-log, fitted slopes.

Steps where the solver failed (``success`` is False) are marked with red crosses on
every plot over time (and on the path plot), so they are not mistaken for good steps.

This module reads result files only; it imports nothing from ``problems``, ``solvers``
or ``bench``.
"""

from __future__ import annotations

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

from reports.outpaths import save_figure  # noqa: E402
from reports.runs import Run, load_run  # noqa: E402  (re-exported: callers import them from here)

__all__ = ["Run", "load_run", "plot_paths", "plot_surge", "plot_inputs", "plot_value_functions",
           "plot_solve_times", "plot_scaling"]

_BOUND_SHOWN_MAX = 50.0  # vs bounds of larger magnitude are stated, not drawn
_LAST_ENTRIES = ("start", "failed step")
_OUTSIDE = dict(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
_FAIL_STYLE = dict(marker="x", color="red", linestyle="none", markersize=7, zorder=5)


# ---------------------------------------------------------------------------- helpers

_RUN_COLORS = ("C0", "C1", "C2", "C4", "C5", "C6", "C7", "C8", "C9")  # no red: red marks failures


def _as_runs(runs: Run | Sequence[Run]) -> list[Run]:
    """One run or several, as a non-empty list."""
    out = [runs] if isinstance(runs, Run) else list(runs)
    if not out:
        raise ValueError("no runs to plot")
    return out


def _color(i: int) -> str:
    return _RUN_COLORS[i % len(_RUN_COLORS)]


def _marker_line(i: int) -> tuple[str, str]:
    """(marker, line style) of line i: a new pair each time the colours come round again, so that more lines than
    colours stay apart."""
    cycle = i // len(_RUN_COLORS)
    return "os^Dv"[cycle % 5], ("-", "--", ":", "-.")[cycle % 4]


def _col(run: Run, name: str) -> np.ndarray:
    """A trajectory column as floats (missing → NaN)."""
    return run.traj[name].to_numpy(dtype=float, na_value=np.nan)


def _save(fig: Figure, out_png: str | Path) -> None:
    save_figure(fig, out_png, dpi=120, bbox_inches="tight")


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


def _mark_failures(ax: Axes, t: np.ndarray, v: np.ndarray, mask: np.ndarray, label: bool) -> bool:
    """Failed steps on the curve where it has a value there, else on the bottom edge; whether any were drawn."""
    return _mark_failed(ax, t, v, mask, label) or _mark_failed_times(ax, t, mask, label)


def _legend(ax: Axes, **kw: Any) -> None:
    """Legend if there is more than one entry, with the marker entries ("failed step", ...) last."""
    handles, labels = ax.get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: labels[i] in _LAST_ENTRIES)
    if len(handles) > 1:
        ax.legend([handles[i] for i in order], [labels[i] for i in order], **kw)


def _union_legend(axes: Sequence[Axes]) -> None:
    """One legend on the first panel: its entries, then those only other panels have; marker entries last."""
    entries = list(zip(*axes[0].get_legend_handles_labels()))
    seen = {lab for _, lab in entries}
    for ax in axes[1:]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in seen:
                entries.append((h, lab))
                seen.add(lab)
    entries.sort(key=lambda e: e[1] in _LAST_ENTRIES)
    if entries:
        axes[0].legend([h for h, _ in entries], [lab for _, lab in entries], fontsize="small", **_OUTSIDE)


def _steps(v: np.ndarray) -> np.ndarray:
    """Held input values for a steps-post plot: the empty last row repeats the last input."""
    v = v.copy()
    if len(v) > 1 and np.isnan(v[-1]):
        v[-1] = v[-2]
    return v


def _positive(v: np.ndarray) -> np.ndarray:
    """Values for a log axis: non-positive and empty cells become NaN."""
    v = v.astype(float).copy()
    v[~(v > 0)] = np.nan
    return v


def _finish(fig: Figure, axes: Sequence[Axes], title: str, out_png: str | Path) -> None:
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.align_ylabels(axes)
    fig.tight_layout()
    _save(fig, out_png)


# ---------------------------------------------------------------------------- figures


def plot_paths(runs: Run | Sequence[Run], out_png: str | Path, title: str) -> None:
    """Fig. 1 / Fig. 4: the reference path (dashed black) and each run's (x, y) trajectory."""
    runs = _as_runs(runs)
    fig, ax = plt.subplots(figsize=(7, 5))
    longest = max(runs, key=lambda r: np.ptp(r.path["s"].to_numpy()) if len(r.path) else 0.0)
    ax.plot(longest.path["x"], longest.path["y"], "k--", lw=1.2, label="reference path")
    any_failed = False
    for i, run in enumerate(runs):
        x, y = _col(run, "x"), _col(run, "y")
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


def plot_surge(runs: Run | Sequence[Run], out_png: str | Path, title: str) -> None:
    """Fig. 2 / Fig. 5: surge velocity u(t) of each run, with u_ref as a horizontal line."""
    runs = _as_runs(runs)
    fig, ax = plt.subplots(figsize=(8, 4))
    any_failed = False
    for i, run in enumerate(runs):
        t, u = _col(run, "t"), _col(run, "u")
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


_INPUT_PANELS = (("Fu", "$F_u$ [N]"), ("Fv", "$F_v$ [N]"), ("Fr", r"$F_r$ [N$\cdot$m]"), ("vs", "$v_s$ [m/s]"))


_SDDOT_LABEL = r"$\ddot s$ [m/s$^2$]"


def _second_order(run: Run) -> bool:
    """Whether the run's fourth input is s̈ (the path dynamics (39), implied by error coordinates)."""
    switches = run.meta.get("switches") or {}
    return run.meta.get("coordinates") == "error" or switches.get("path_dynamics") == "second-order"


def _bounds(run: Run, col: str) -> tuple[Any, Any]:
    if col == "vs":
        return run.meta.get("vs_min"), run.meta.get("vs_max")
    f = float(run.meta["force_max"][("Fu", "Fv", "Fr").index(col)])
    return -f, f


def _draw_bounds(ax: Axes, col: str, runs: Sequence[Run]) -> None:
    """Every distinct bound of the runs as a dashed line; far-off vs bounds are stated, not drawn."""
    values = sorted({float(b) for r in runs for b in _bounds(r, col) if b is not None and np.isfinite(float(b))})
    hidden = [v for v in values if col == "vs" and abs(v) > _BOUND_SHOWN_MAX]  # would flatten the plot
    for j, b in enumerate(v for v in values if v not in hidden):
        ax.axhline(b, color="k", ls="--", lw=0.9, label=None if j else "bound")
    if hidden:
        ax.set_title(f"bound(s) {', '.join(f'{v:g}' for v in hidden)} m/s not drawn (off scale)",
                     fontsize="small", loc="right")


def plot_inputs(runs: Run | Sequence[Run], out_png: str | Path, title: str) -> None:
    """Fig. 3 / Fig. 6: Fu, Fv, Fr and the path input vs over time, as held steps, with bounds.

    One run or several overlaid; failed steps are red crosses on each run's curve.
    """
    runs = _as_runs(runs)
    single = len(runs) == 1
    second = [_second_order(r) for r in runs]
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9.5, 8.5))
    for ax, (col, ylabel) in zip(axes, _INPUT_PANELS):
        marked = False
        for i, run in enumerate(runs):
            t, v = _col(run, "t"), _steps(_col(run, col))
            ax.plot(t, v, drawstyle="steps-post", color=_color(i), lw=1.3 if single else 1.1,
                    alpha=1.0 if single else 0.85, label="input (held on $[t_k, t_{k+1})$)" if single else run.label)
            marked |= _mark_failures(ax, t, v, run.failed, label=not marked)
        if col == "vs" and any(second):
            # Under (39) the column holds s̈; its bound (sddot_max) is not in run.json, vs_min/vs_max bound ṡ.
            ylabel = _SDDOT_LABEL if all(second) else f"{ylabel} / {_SDDOT_LABEL}"
            first = [r for r, so in zip(runs, second) if not so]
            if first:
                _draw_bounds(ax, col, first)
        else:
            _draw_bounds(ax, col, runs)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    _union_legend(axes)
    _finish(fig, axes, title, out_png)


def _j1(run: Run) -> tuple[np.ndarray, bool]:
    """J1* where the run has it (LO), else J1; and whether it was J1*."""
    star = _col(run, "J1_star")
    return (star, True) if np.isfinite(star).any() else (_col(run, "J1"), False)


def plot_value_functions(runs: Run | Sequence[Run], out_png: str | Path, title: str) -> None:
    """Fig. 7: J1 (J1* under LO) and J2 of the applied plans over time, on log y-axes (two panels).

    One run or several overlaid; failed steps are red crosses.
    """
    runs = _as_runs(runs)
    single = len(runs) == 1
    star = any(_j1(r)[1] for r in runs)
    is_lo = any(str(r.meta.get("formulation", "")).lower() == "lo" for r in runs)
    names = (("$J_1^*$ (stage 1)" if star else "$J_1$", "path-following cost"),
             ("$J_2^*$ (stage 2)" if is_lo else "$J_2$", "speed-assignment cost"))
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(9.5, 6))
    for k, (ax, (name, what)) in enumerate(zip(axes, names)):
        drawn = marked = False
        for i, run in enumerate(runs):
            t, v = _col(run, "t"), _positive(_j1(run)[0] if k == 0 else _col(run, "J2"))
            if np.isfinite(v).any():
                ax.semilogy(t, v, color=("C0", "C1")[k] if single else _color(i), lw=1.4 if single else 1.2,
                            marker="." if single else None, ms=3, label=name if single else run.label)
                drawn = True
            marked |= _mark_failures(ax, t, v, run.failed, label=not marked)
        if not drawn:
            ax.set_yscale("log")
            ax.text(0.5, 0.5, f"no positive values of {name}", transform=ax.transAxes, ha="center", va="center")
        ax.set_ylabel(f"{name} [-]\n({what})")
        ax.grid(True, which="both", alpha=0.3)
        if single:
            _legend(ax, fontsize="small", **_OUTSIDE)
    if not single:
        _union_legend(axes)
    _finish(fig, axes, title, out_png)


def plot_solve_times(runs: Run | Sequence[Run], out_png: str | Path, title: str) -> None:
    """Per-step solve-time distribution of each run (box plot, ms, log scale); failed steps in red."""
    runs = _as_runs(runs)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(runs) + 3.0), 4.5))
    data, ticks = [], []
    for run in runs:
        ms = _col(run, "solve_time_s") * 1e3
        keep = np.isfinite(ms) & (ms > 0)
        data.append(ms[keep] if keep.any() else np.array([np.nan]))
        ticks.append(f"{run.label}\n(n={int(keep.sum())}, failed={int((run.failed & keep).sum())})")
    positions = np.arange(1, len(runs) + 1)
    ax.boxplot(data, positions=positions, widths=0.5, whis=(0, 100), showmeans=True,
               medianprops=dict(color="C1"), meanprops=dict(marker="^", markerfacecolor="C2", markeredgecolor="C2"))
    any_failed = False
    for p, run in zip(positions, runs):
        ms = _col(run, "solve_time_s") * 1e3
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


def plot_scaling(table: pd.DataFrame, out_png: str | Path, title: str) -> dict[str, float]:
    """Median warm step time over the horizon N per solver, log-log, with fitted slopes.

    ``table`` has columns solver, horizon, median_step_s; returns the slope per solver
    (least squares of log t on log N).
    """
    fig, ax = plt.subplots(figsize=(8, 5))
    slopes: dict[str, float] = {}
    for i, (solver, rows) in enumerate(table.groupby("solver", sort=False)):
        rows = rows.sort_values("horizon")
        N = rows["horizon"].to_numpy(dtype=float, na_value=np.nan)
        t = rows["median_step_s"].to_numpy(dtype=float, na_value=np.nan) * 1e3
        ok = np.isfinite(N) & (N > 0) & np.isfinite(t) & (t > 0)
        N, t = N[ok], t[ok]
        if len(N) >= 2:
            slopes[solver] = float(np.polyfit(np.log(N), np.log(t), 1)[0])
        label = f"{solver} (slope {slopes[solver]:.2f})" if solver in slopes else solver
        marker, line = _marker_line(i)
        ax.loglog(N, t, marker=marker, linestyle=line, color=_color(i), lw=1.3, label=label)
    ax.set_xlabel("horizon N")
    ax.set_ylabel("median solve time per warm step [ms]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax, fontsize="small", **_OUTSIDE)
    _save(fig, out_png)
    return slopes
