"""The study report: which solver a user should pick, from a study directory's store files only.

Reads DIR/study.json (the study's run keys), DIR/study.sqlite (table ``runs``) and, for the
same-answer check of a comparison, the trajectories DIR/trajectories/<run_key>.(parquet|csv).
Writes ``index.html`` (self-contained, figures embedded), ``README.md`` (the same tables,
figures linked), ``figures/*.png`` and ``tables/*.csv`` into the output directory.

Definitions (stated in the report too):

* a run is **solved** when it ran every planned step (no timeout, error, crash or guard) and
  at least SOLVED_FRACTION of its steps succeeded; a run that is not solved counts as never
  solved in the performance profiles;
* **time per step**: the shifted geometric mean exp(mean(log(t + s))) − s, shift s = SHIFT_MS,
  over every applied step (failed steps at their measured time); per run, and over every step of
  a group of runs;
* **performance profile** (Dolan and Moré 2002): for solver s on problem p (a scenario, the median
  over repeats), r = t_p,s / min over solvers of t_p,s; ρ_s(τ) = share of problems with r ≤ τ;
* **closed-loop quality**: the RMS path error over t ≥ T/2 [m], averaged over the family's
  scenarios (lower is better); qualities within QUALITY_TIE (relative) are a tie, broken by time;
* **recommendation** for a family and a real-time budget b per step (0.1, 1, 10 ms and Δt): among
  the solvers whose steps succeeded within b in at least SOLVED_FRACTION of all planned steps of
  the family, the one with the best quality; "none" when no solver qualifies;
* **same answer** (comparisons, rows of role ``reference``): a configuration's closed loop is
  the reference's when its position stays within SAME_ANSWER_M of the reference closed loop's
  at every common sampling instant; speed is ranked among those only.
"""

from __future__ import annotations

import base64
import html
import json
import math
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from reports.outpaths import save_figure, write_text  # noqa: E402

SHIFT_MS = 1.0
SOLVED_FRACTION = 0.99
QUALITY_TIE = 0.05
SAME_ANSWER_M = 0.01
BUDGETS = (("0.1 ms", "ok_within_100us"), ("1 ms", "ok_within_1ms"), ("10 ms", "ok_within_10ms"),
           ("Δt", "ok_within_dt"))
STORE, MANIFEST = "study.sqlite", "study.json"


class StudyFileError(ValueError):
    """A study directory that cannot be read: ``<file>: <what is wrong>``."""


def is_study(folder: str | Path) -> bool:
    """Whether ``folder`` is a study directory (mompc report dispatches on this)."""
    return (Path(folder) / STORE).is_file() and (Path(folder) / MANIFEST).is_file()


@dataclass
class Study:
    folder: Path
    manifest: dict
    runs: pd.DataFrame
    environments: dict[str, dict] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return str(self.manifest.get("study", self.folder.name))


def load_study(folder: str | Path) -> Study:
    folder = Path(folder)
    if not is_study(folder):
        raise StudyFileError(f"{folder}: not a study directory (no {STORE} and {MANIFEST})")
    try:
        manifest = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise StudyFileError(f"{folder / MANIFEST}: {exc}") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("run_keys"), list):
        raise StudyFileError(f"{folder / MANIFEST}: run_keys: missing")
    try:
        # Read-write mode, SELECTs only: a read-only connection to a WAL database leaves an empty -wal file behind.
        db = sqlite3.connect(f"file:{folder / STORE}?mode=rw", uri=True)
        try:
            runs = pd.read_sql_query("SELECT * FROM runs", db)
            envs = {k: json.loads(v) for k, v in db.execute("SELECT id, value FROM environments")}
        finally:
            db.close()
    except (sqlite3.Error, ValueError) as exc:
        raise StudyFileError(f"{folder / STORE}: {exc}") from None
    keys = set(manifest["run_keys"])
    runs = runs[runs["run_key"].isin(keys)].reset_index(drop=True)
    return Study(folder, manifest, runs, envs)


# -- numbers -----------------------------------------------------------------------------------
def _num(series: pd.Series) -> np.ndarray:
    return pd.to_numeric(series, errors="coerce").to_numpy(dtype=float)


def solved_mask(runs: pd.DataFrame) -> np.ndarray:
    steps, planned, failed = _num(runs["steps"]), _num(runs["steps_planned"]), _num(runs["failed_steps"])
    status_ok = runs["status"].isin(["ok", "failed"]).to_numpy()
    return status_ok & (steps >= planned) & (steps - failed >= SOLVED_FRACTION * planned)


def run_sgm_ms(runs: pd.DataFrame) -> np.ndarray:
    steps = _num(runs["steps"])
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(steps > 0, np.exp(_num(runs["log_shifted_sum"]) / steps) - SHIFT_MS, np.nan)


def group_sgm_ms(group: pd.DataFrame) -> float:
    steps = float(np.nansum(_num(group["steps"])))
    return float(math.exp(np.nansum(_num(group["log_shifted_sum"])) / steps) - SHIFT_MS) if steps > 0 else math.nan


def _solvers(runs: pd.DataFrame) -> list[str]:
    return list(dict.fromkeys(runs["solver"]))


def success_table(runs: pd.DataFrame) -> pd.DataFrame:
    """Per solver and family: runs, solved runs, step success rate, the statuses counted."""
    out = []
    for (solver, family), g in runs.groupby(["solver", "family"], sort=False):
        planned = float(np.nansum(_num(g["steps_planned"])))
        good = float(np.nansum(_num(g["steps"]) - _num(g["failed_steps"])))
        counts = g["status"].value_counts()
        out.append({"solver": solver, "family": family, "runs": len(g), "solved": int(solved_mask(g).sum()),
                    "step_success": good / planned if planned else math.nan,
                    "statuses": ", ".join(f"{n} {s}" for s, n in counts.items())})
    return pd.DataFrame(out)


def timing_table(runs: pd.DataFrame) -> pd.DataFrame:
    """Per solver (all families) then per solver and family: shifted geometric mean of the step time."""
    out = []
    for solver, g in runs.groupby("solver", sort=False):
        out.append(_timing_row(solver, "all", g))
    for (solver, family), g in runs.groupby(["solver", "family"], sort=False):
        out.append(_timing_row(solver, family, g))
    return pd.DataFrame(out)


def _timing_row(solver: str, family: str, g: pd.DataFrame) -> dict:
    return {"solver": solver, "family": family, "runs": len(g), "steps": int(np.nansum(_num(g["steps"]))),
            "sgm_ms": group_sgm_ms(g), "median_ms": float(np.nanmedian(_num(g["median_solve_ms"])))
            if np.isfinite(_num(g["median_solve_ms"])).any() else math.nan,
            "first_step_ms": float(np.nanmedian(_num(g["first_solve_ms"])))
            if np.isfinite(_num(g["first_solve_ms"])).any() else math.nan}


def problem_costs(runs: pd.DataFrame) -> pd.DataFrame:
    """(family, scenario_id) × solver: time per step of solved runs (median over repeats), inf otherwise."""
    df = runs.assign(_t=run_sgm_ms(runs), _ok=solved_mask(runs))
    rows = []
    for (family, sid, solver), g in df.groupby(["family", "scenario_id", "solver"], sort=False):
        t = float(np.median(g["_t"])) if g["_ok"].all() else math.inf
        rows.append({"family": family, "scenario_id": sid, "solver": solver, "t": t})
    return pd.DataFrame(rows)


def performance_profile(costs: pd.DataFrame, taus: np.ndarray) -> dict[str, np.ndarray]:
    """ρ_s(τ) of every solver over the problems in ``costs`` (failures never count as solved)."""
    wide = costs.pivot_table(index=["family", "scenario_id"], columns="solver", values="t", aggfunc="first")
    best = wide.min(axis=1).to_numpy()
    out = {}
    for s in wide.columns:
        with np.errstate(invalid="ignore", divide="ignore"):
            r = wide[s].to_numpy() / best
        r = np.where(np.isfinite(r), r, np.inf)
        out[s] = np.array([np.mean(r <= tau) for tau in taus]) if len(r) else np.zeros(len(taus))
    return out


def quality_table(runs: pd.DataFrame) -> pd.DataFrame:
    """Per family and solver: mean over the scenarios of the RMS path error (median over repeats)."""
    rows = []
    for (family, solver), g in runs.groupby(["family", "solver"], sort=False):
        per = g.groupby("scenario_id")["rms_path_error"].median()
        complete = per.notna().all() and len(per)
        rows.append({"family": family, "solver": solver, "scenarios": len(per),
                     "quality_m": float(per.mean()) if complete else math.nan, "sgm_ms": group_sgm_ms(g)})
    return pd.DataFrame(rows)


def recommendations(runs: pd.DataFrame) -> pd.DataFrame:
    """For every family (and all together) and budget: the pick, with the numbers that decided it."""
    rows = []
    families = list(dict.fromkeys(runs["family"])) + ["all"]
    for family in families:
        fam = runs if family == "all" else runs[runs["family"] == family]
        quality = {}
        for solver, g in fam.groupby("solver", sort=False):
            per = g.groupby(["family", "scenario_id"])["rms_path_error"].median()
            quality[solver] = float(per.mean()) if len(per) and per.notna().all() else math.nan
        sgm = {s: group_sgm_ms(g) for s, g in fam.groupby("solver", sort=False)}
        for budget, column in BUDGETS:
            share = {}
            for solver, g in fam.groupby("solver", sort=False):
                planned = float(np.nansum(_num(g["steps_planned"])))
                share[solver] = float(np.nansum(_num(g[column]))) / planned if planned else 0.0
            eligible = [s for s in share if share[s] >= SOLVED_FRACTION and math.isfinite(quality[s])]
            row = {"family": family, "budget": budget, "eligible": len(eligible), "of": len(share)}
            if eligible:
                best_q = min(quality[s] for s in eligible)
                tied = [s for s in eligible if quality[s] <= best_q * (1 + QUALITY_TIE) + 1e-12]
                pick = min(tied, key=lambda s: (sgm[s], s))
                others = sorted((s for s in eligible if s != pick), key=lambda s: (quality[s], sgm[s]))
                row.update(pick=pick, within_budget=share[pick], quality_m=quality[pick], sgm_ms=sgm[pick],
                           runner_up=others[0] if others else "",
                           runner_up_quality_m=quality[others[0]] if others else math.nan,
                           tie=len(tied) > 1,
                           reason=(f"best quality {quality[pick]:.4g} m" + (f", tied within {QUALITY_TIE:.0%} "
                                   f"with {', '.join(t for t in tied if t != pick)}: faster" if len(tied) > 1 else "")
                                   + f"; {share[pick]:.1%} of steps ok within {budget}"))
            else:
                closest = max(share, key=lambda s: share[s]) if share else ""
                row.update(pick="none", within_budget=share.get(closest, math.nan), quality_m=math.nan,
                           sgm_ms=math.nan, runner_up="", runner_up_quality_m=math.nan, tie=False,
                           reason=(f"no solver has {SOLVED_FRACTION:.0%} of its steps ok within {budget}; closest: "
                                   f"{closest} with {share.get(closest, 0):.1%}") if closest else "no runs")
            rows.append(row)
    return pd.DataFrame(rows)


# -- comparisons: the same answer --------------------------------------------------------------
def _trajectory(folder: Path, relative: str | None) -> pd.DataFrame | None:
    if not relative or not isinstance(relative, str):
        return None
    path = folder / relative
    if not path.is_file():
        return None
    if path.suffix == ".parquet":
        return pd.read_parquet(path)
    try:
        from reports.read import TRAJECTORY, read_table

        return read_table(path, TRAJECTORY)
    except ImportError:  # pragma: no cover
        return pd.read_csv(path)


def trajectory_distance(a: pd.DataFrame, b: pd.DataFrame) -> float:
    """max over the common sampling instants of ‖(x, y)_a − (x, y)_b‖ [m]; inf where one is not finite."""
    n = min(len(a), len(b))
    if n == 0:
        return math.inf
    dx = _num(a["x"].iloc[:n]) - _num(b["x"].iloc[:n])
    dy = _num(a["y"].iloc[:n]) - _num(b["y"].iloc[:n])
    d = np.hypot(dx, dy)
    return float(np.max(np.where(np.isfinite(d), d, np.inf)))


def same_answer_table(study: Study) -> pd.DataFrame | None:
    """Per scenario and configuration: distance to the reference closed loop, group, timing over the repeats."""
    runs = study.runs
    if "role" not in runs or not (runs["role"] == "reference").any():
        return None
    out = []
    for family, fam in runs.groupby("family", sort=False):
        ref = fam[fam["role"] == "reference"].sort_values("repeat")
        ref_traj = _trajectory(study.folder, ref["trajectory"].iloc[0]) if len(ref) else None
        ref_median = float(np.nanmedian(_num(ref["median_solve_ms"]))) if len(ref) else math.nan
        for solver, g in fam.groupby("solver", sort=False):
            timed = g[g["repeat"].notna()]
            dist = math.inf
            for rel in g.sort_values("repeat")["trajectory"]:
                traj = _trajectory(study.folder, rel)
                if traj is not None and ref_traj is not None:
                    dist = trajectory_distance(traj, ref_traj)
                    break
            med = _num(timed["median_solve_ms"])
            med_f = med[np.isfinite(med)]
            median = float(np.median(med_f)) if med_f.size else math.nan
            out.append({
                "scenario": family, "solver": solver, "reference": bool((g["role"] == "reference").all()),
                "same_answer": bool(ref_traj is not None and dist <= SAME_ANSWER_M), "distance_m": dist,
                "repeats": len(g), "median_ms": median,
                "spread_ms": f"{med_f.min():.3g}–{med_f.max():.3g}" if med_f.size else "",
                "p95_ms": float(np.nanmedian(_num(g["p95_solve_ms"]))) if med_f.size else math.nan,
                "first_step_ms": float(np.nanmedian(_num(g["first_solve_ms"]))) if med_f.size else math.nan,
                "failed_steps": int(np.nanmax(_num(g["failed_steps"]))) if len(g) else 0,
                "statuses": ", ".join(f"{n} {s}" for s, n in g["status"].value_counts().items()),
                "speedup_vs_reference": ref_median / median if median and math.isfinite(median) else math.nan,
                "rms_path_error_m": float(np.nanmedian(_num(g["rms_path_error"]))),
            })
    df = pd.DataFrame(out)
    if df.empty:
        return df
    df["group"] = np.where(df["same_answer"], "same answer", "different answer")
    return df.sort_values(["scenario", "same_answer", "median_ms"], ascending=[True, False, True],
                          kind="stable").reset_index(drop=True)


def _fmt_ms(v: float) -> str:
    return "–" if not math.isfinite(v) else (f"{v:.3g} ms")


def verdict(study: Study, recs: pd.DataFrame, same: pd.DataFrame | None) -> list[str]:
    """The headline's sentences, each from the data."""
    lines = []
    if same is not None and not same.empty:
        for scenario, g in same.groupby("scenario", sort=False):
            ok = g[g["same_answer"]]
            bad = g[~g["same_answer"]]
            sentence = (f"{scenario}: {len(ok)} of {len(g)} configurations follow the reference closed loop "
                        f"(within {SAME_ANSWER_M * 100:g} cm at every step)")
            if len(ok):
                fastest = ok.iloc[0]
                sentence += (f"; the fastest of them is {fastest['solver']} ({_fmt_ms(fastest['median_ms'])} median "
                             f"per step, {fastest['spread_ms']} ms over {fastest['repeats']} repeats"
                             + (f", {fastest['speedup_vs_reference']:.2g}× the reference" if math.isfinite(
                                 fastest['speedup_vs_reference']) and not fastest['reference'] else "") + ")")
            if len(bad):
                sentence += "; a different answer: " + ", ".join(
                    f"{r.solver} ({'diverged or incomplete' if not math.isfinite(r.distance_m) else f'{r.distance_m:.3g} m'})"
                    for r in bad.itertuples())
            lines.append(sentence + ".")
        return lines
    allrec = recs[recs["family"] == "all"]
    for r in allrec.itertuples():
        fam = recs[(recs["budget"] == r.budget) & (recs["family"] != "all")]
        picks = fam["pick"].value_counts()
        detail = ", ".join(f"{p} on {n}" for p, n in picks.items())
        if r.pick == "none":
            lines.append(f"Within {r.budget} per step: no solver qualifies over all families ({r.reason}); "
                         f"per family: {detail} of {len(fam)}.")
        else:
            lines.append(f"Within {r.budget} per step: pick {r.pick} ({r.within_budget:.1%} of steps ok within the budget, "
                         f"RMS path error {r.quality_m:.3g} m); per family: {detail} of {len(fam)}.")
    return lines


# -- figures -----------------------------------------------------------------------------------
def _colors(solvers: list[str]) -> dict[str, Any]:
    cmap = plt.get_cmap("tab10")
    return {s: cmap(i % 10) for i, s in enumerate(solvers)}


def figure_profiles(runs: pd.DataFrame, path: Path) -> None:
    costs = problem_costs(runs)
    families = list(dict.fromkeys(runs["family"]))
    panels = ["all"] + (families if len(families) > 1 else [])
    cols = min(4, len(panels))
    nrows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.6 * cols, 2.9 * nrows), squeeze=False)
    finite = costs["t"].replace(np.inf, np.nan)
    ratio_max = 10.0
    if finite.notna().any():
        best = costs.assign(t=finite).groupby(["family", "scenario_id"])["t"].transform("min")
        r = (finite / best).replace([np.inf], np.nan)
        ratio_max = max(2.0, float(np.nanmax(r)) * 1.5) if r.notna().any() else 10.0
    taus = np.geomspace(1.0, ratio_max, 200)
    colors = _colors(_solvers(runs))
    for ax, panel in zip(axes.ravel(), panels):
        sub = costs if panel == "all" else costs[costs["family"] == panel]
        for s, rho in performance_profile(sub, taus).items():
            ax.step(taus, rho, where="post", label=s, color=colors[s])
        n = sub.groupby(["family", "scenario_id"]).ngroups
        ax.set_xscale("log")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{panel} ({n} scenarios)", fontsize=9)
        ax.set_xlabel("τ: time per step / best", fontsize=8)
        ax.set_ylabel("share solved within τ", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Performance profiles (shifted geometric mean per step, shift {SHIFT_MS:g} ms; unsolved: never)",
                 fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def figure_quality_speed(runs: pd.DataFrame, path: Path) -> None:
    q = quality_table(runs)
    colors = _colors(_solvers(runs))
    families = list(dict.fromkeys(runs["family"]))
    markers = "osD^v<>pP*hX"
    fig, ax = plt.subplots(figsize=(9.5, 4.8))
    for row in q.itertuples():
        if not (math.isfinite(row.quality_m) and math.isfinite(row.sgm_ms)) or row.quality_m <= 0 or row.sgm_ms <= 0:
            continue
        ax.scatter(row.sgm_ms, row.quality_m, color=colors[row.solver],
                   marker=markers[families.index(row.family) % len(markers)], s=30, alpha=0.8)
    for s in colors:
        ax.scatter([], [], color=colors[s], label=s)
    for i, f in enumerate(families):
        ax.scatter([], [], color="grey", marker=markers[i % len(markers)], label=f"family {f}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"time per step [ms] (shifted geometric mean, shift {SHIFT_MS:g} ms)")
    ax.set_ylabel("RMS path error, t ≥ T/2 [m] (mean over scenarios)")
    ax.set_title("Closed-loop quality against speed (lower left is better)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


# -- writing -----------------------------------------------------------------------------------
def _fmt(df: pd.DataFrame) -> pd.DataFrame:
    def cell(v: Any) -> str:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return "–"
        if isinstance(v, (bool, np.bool_)):
            return "yes" if v else "no"
        if isinstance(v, (float, np.floating)):
            if math.isinf(v):
                return "∞"
            return f"{v:.4g}"
        return str(v)

    return df.apply(lambda col: col.map(cell)) if not df.empty else df


def _pct(df: pd.DataFrame, cols: tuple[str, ...]) -> pd.DataFrame:
    df = df.copy()
    for c in cols:
        if c in df:
            df[c] = df[c].map(lambda v: "–" if not isinstance(v, (int, float)) or math.isnan(v) else f"{v:.1%}")
    return df


def _html_table(df: pd.DataFrame) -> str:
    return _fmt(df).to_html(index=False, border=0, classes="t", escape=True)


def _md_table(df: pd.DataFrame) -> str:
    return _fmt(df).to_markdown(index=False) if not df.empty else "(none)"


def write_study_report(folder: str | Path, out: str | Path | None = None,
                       links: dict[str, str] | None = None) -> dict:
    """Write the report of the study in ``folder`` into ``out`` (default: the folder); return its summary."""
    study = load_study(folder)
    out = Path(out) if out is not None else study.folder
    (out / "figures").mkdir(parents=True, exist_ok=True)
    (out / "tables").mkdir(exist_ok=True)
    runs = study.runs
    timed = runs  # the reference configuration's runs are timed like every other
    success = success_table(timed) if len(timed) else pd.DataFrame()
    timing = timing_table(timed) if len(timed) else pd.DataFrame()
    recs = recommendations(timed) if len(timed) else pd.DataFrame()
    same = same_answer_table(study)
    lines = verdict(study, recs, same) if len(timed) else ["No runs recorded yet."]
    figures = {}
    if len(timed):
        figure_profiles(timed, out / "figures" / "profiles.png")
        figure_quality_speed(timed, out / "figures" / "quality_speed.png")
        figures = {"profiles": "figures/profiles.png", "quality_speed": "figures/quality_speed.png"}
    tables = {"success": success, "timing": timing, "recommendations": recs}
    if same is not None:
        tables["same_answer"] = same
    for name, df in tables.items():
        write_text(out / "tables" / f"{name}.csv", df.to_csv(index=False))
    summary = {"verdict": lines, "study": study.name, "runs": int(len(runs)),
               "planned_runs": len(study.manifest["run_keys"]),
               "statuses": {s: {k: int(v) for k, v in g["status"].value_counts().items()}
                            for s, g in runs.groupby("solver", sort=False)},
               "recommendations": _records(recs[recs["family"] == "all"]) if len(recs) else [],
               "same_answer": _records(same) if same is not None else None}
    write_text(out / "index.html", _html(study, lines, success, timing, recs, same, out, figures, links or {}))
    write_text(out / "README.md", _markdown(study, lines, success, timing, recs, same, figures, links or {}))
    return summary


def _records(df: pd.DataFrame) -> list[dict]:
    out = []
    for rec in df.to_dict("records"):
        out.append({k: (None if isinstance(v, float) and not math.isfinite(v) else
                        v.item() if hasattr(v, "item") else v) for k, v in rec.items()})
    return out


def _definitions() -> list[str]:
    return [
        f"A run is solved when it ran every planned step (no timeout, error, crash or guard) and at least "
        f"{SOLVED_FRACTION:.0%} of its steps succeeded; unsolved runs count as never solved in the profiles.",
        f"Time per step: shifted geometric mean exp(mean(log(t + s))) − s with shift s = {SHIFT_MS:g} ms over every "
        "applied step, failed steps at their measured time. The median columns are over the steady-state steps "
        "(the first, cold step is reported apart).",
        "Closed-loop quality: RMS path error over t ≥ T/2, averaged over the family's scenarios (lower is better); "
        f"qualities within {QUALITY_TIE:.0%} are a tie, decided by time per step.",
        f"Recommendation: among the solvers with at least {SOLVED_FRACTION:.0%} of all planned steps of the family "
        "successful within the budget, the best quality; none when no solver qualifies.",
        f"Same answer (comparisons): the closed loop stays within {SAME_ANSWER_M * 100:g} cm of the reference "
        "closed loop's position at every common sampling instant; speed is ranked among those only.",
    ]


def _notes(study: Study) -> list[str]:
    runs = study.runs
    notes = []
    env = study.environments.get(study.manifest.get("environment", ""), {})
    if env:
        load = env.get("load_avg")
        notes.append(f"Machine: {env.get('cpu_model', '?')}, {env.get('affinity_cpus') or env.get('cpu_count')} "
                     f"cores usable; load average at the start {', '.join(f'{x:.2f}' for x in load) if load else '?'}; "
                     f"commit {str(env.get('git_commit') or '?')[:12]}{' (dirty)' if env.get('git_dirty') else ''}.")
    notes.append(f"Engine: {study.manifest.get('engine')} with {study.manifest.get('workers')} worker(s); trajectories "
                 f"stored as {study.manifest.get('trajectory_format')}.")
    missing = len(study.manifest["run_keys"]) - len(runs)
    if missing:
        notes.append(f"{missing} of the study's {len(study.manifest['run_keys'])} runs have no row yet (the study "
                     "was interrupted): re-run the same command to finish it.")
    return notes


def _img(out: Path, rel: str, alt: str) -> str:
    data = base64.b64encode((out / rel).read_bytes()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}" style="max-width:100%">'


_CSS = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1200px;padding:0 1em;color:#222}
table.t{border-collapse:collapse;font-size:13px;margin:0.5em 0 1.5em}
table.t td,table.t th{border-bottom:1px solid #ddd;padding:3px 8px;text-align:left}
table.t th{background:#f4f4f4} .verdict{background:#eef6ee;border-left:4px solid #4a4;padding:0.6em 1em}
.note{color:#555;font-size:13px}"""


def _views(success, timing, recs, same):
    views = []
    if same is not None and not same.empty:
        cols = ["scenario", "group", "solver", "reference", "distance_m", "median_ms", "spread_ms", "p95_ms", "first_step_ms",
                "speedup_vs_reference", "failed_steps", "statuses", "rms_path_error_m"]
        views.append(("Same answer, then speed (per scenario)", same[cols]))
    if not recs.empty:
        r = _pct(recs[["family", "budget", "pick", "within_budget", "quality_m", "sgm_ms", "runner_up",
                       "runner_up_quality_m", "eligible", "of", "reason"]], ("within_budget",))
        views.append(("Recommendation per family and real-time budget per step", r))
    if not success.empty:
        views.append(("Success per solver and family", _pct(success, ("step_success",))))
    if not timing.empty:
        views.append(("Time per step", timing))
    return views


def _html(study, lines, success, timing, recs, same, out, figures, links) -> str:
    parts = [f"<!doctype html><html lang=en><head><meta charset=utf-8><title>Study {html.escape(study.name)}</title>"
             f"<style>{_CSS}</style></head><body>", f"<h1>Study {html.escape(study.name)}</h1>",
             '<div class="verdict">' + "".join(f"<p>{html.escape(x)}</p>" for x in lines) + "</div>"]
    for text, href in links.items():
        parts.append(f'<p><a href="{html.escape(href)}">{html.escape(text)}</a></p>')
    for title, df in _views(success, timing, recs, same):
        parts += [f"<h2>{html.escape(title)}</h2>", _html_table(df)]
    if "profiles" in figures:
        parts += ["<h2>Performance profiles</h2>", _img(out, figures["profiles"], "performance profiles")]
    if "quality_speed" in figures:
        parts += ["<h2>Closed-loop quality against speed</h2>", _img(out, figures["quality_speed"], "quality vs speed")]
    parts.append("<h2>Definitions</h2><ul>" + "".join(f"<li>{html.escape(d)}</li>" for d in _definitions()) + "</ul>")
    parts.append('<h2>Notes</h2><ul class="note">' + "".join(f"<li>{html.escape(n)}</li>" for n in _notes(study))
                 + "</ul></body></html>")
    return "\n".join(parts) + "\n"


def _markdown(study, lines, success, timing, recs, same, figures, links) -> str:
    parts = [f"# Study {study.name}", ""] + [f"> {x}" for x in lines] + [""]
    for text, href in links.items():
        parts += [f"[{text}]({href})", ""]
    for title, df in _views(success, timing, recs, same):
        parts += [f"## {title}", "", _md_table(df), ""]
    for key, title in (("profiles", "Performance profiles"), ("quality_speed", "Closed-loop quality against speed")):
        if key in figures:
            parts += [f"## {title}", "", f"![{title}]({figures[key]})", ""]
    parts += ["## Definitions", ""] + [f"- {d}" for d in _definitions()] + [""]
    parts += ["## Notes", ""] + [f"- {n}" for n in _notes(study)] + [""]
    return "\n".join(parts)
