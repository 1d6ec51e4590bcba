"""The comparison report: result files in, DIR/index.html (self-contained) and DIR/README.md out.

Inputs (any mix of files and directories, searched recursively; formats in docs/formats.md):
closed-loop run directories (run.json, trajectory.csv, summary.json, path.csv),
``solves.csv`` and ``scaling.csv`` (bench/studies.py), ``environment.json``,
pytest-benchmark JSON files, ``theorem1.jsonl`` and ``pareto.csv``. This module reads
those files only; it imports nothing from ``problems``, ``solvers`` or ``bench``.

Statistics, all stated in the report:
* success rate: successful steps (or single solves) over all of them;
* shifted geometric mean of the per-step solve time, shift 1 ms, over every step
  (failed steps at their measured time): exp(mean(log(t + s))) − s;
* real-time violations: steps whose solve time exceeds the sampling period dt;
* objective gap: (f − f_ref)/max(1, |f_ref|) against the reference backend at tight tolerance
  on the same problem, from the solve study.
"""

from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from reports.pareto import plot_pareto
from reports.figures import (
    Run, load_run, plot_inputs_overlay, plot_paths, plot_scaling, plot_solve_times, plot_surge, plot_values_overlay,
)

SHIFT_S = 1e-3  # shift of the geometric mean of solve times [s]
REFERENCE = "ipopt"


def shifted_geometric_mean(values: Sequence[float], shift: float = SHIFT_S) -> float:
    """exp(mean(log(v + shift))) − shift over the finite values (NaN if none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan
    if np.any(v < 0):
        raise ValueError("shifted geometric mean of negative times")
    return float(np.exp(np.mean(np.log(v + shift))) - shift)


# ---------------------------------------------------------------------------- loading


@dataclass
class Results:
    runs: list[Run] = field(default_factory=list)
    summaries: dict[int, dict] = field(default_factory=dict)  # id(run) -> summary.json
    solves: pd.DataFrame | None = None
    scaling: pd.DataFrame | None = None
    benchmarks: pd.DataFrame | None = None
    theorem1: pd.DataFrame | None = None
    pareto: list[Path] = field(default_factory=list)
    environment: dict | None = None


def _concat(a: pd.DataFrame | None, b: pd.DataFrame) -> pd.DataFrame:
    return b if a is None else pd.concat([a, b], ignore_index=True)


def _read_table(file: Path, required: Sequence[str]) -> pd.DataFrame:
    try:
        df = pd.read_csv(file)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ValueError(f"{file}: not a readable CSV table ({str(exc).splitlines()[0]})") from None
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise ValueError(f"{file}: lacks column(s) {', '.join(missing)}")
    return df


def _read_json(file: Path) -> Any:
    try:
        return json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{file}: not valid JSON ({exc})") from None


def _benchmarks(file: Path, data: dict) -> pd.DataFrame:
    rows = []
    for b in data.get("benchmarks", []):
        params = b.get("params") or {}
        stats = b.get("stats") or {}
        rows.append({
            "file": file.name, "group": b.get("group") or "", "name": b.get("name", ""),
            "solver": params.get("config") or params.get("solver_name") or params.get("solver") or "",
            "median_s": stats.get("median"), "min_s": stats.get("min"), "iqr_s": stats.get("iqr"),
            "rounds": stats.get("rounds"), **{f"extra_{k}": v for k, v in (b.get("extra_info") or {}).items()
                                               if isinstance(v, (int, float, str, bool))},
        })
    return pd.DataFrame(rows)


def _add_file(res: Results, file: Path, explicit: bool) -> None:
    name = file.name
    if name == "solves.csv":
        res.solves = _concat(res.solves, _read_table(file, ("scenario", "solver", "case", "start", "success",
                                                            "solve_time_s", "objective_gap_rel", "kkt")))
    elif name == "scaling.csv":
        res.scaling = _concat(res.scaling, _read_table(file, ("scenario", "solver", "horizon", "median_step_s")))
    elif name == "environment.json":
        res.environment = _read_json(file)
    elif name == "pareto.csv":
        _read_table(file, ("trace", "epsilon", "alpha", "J1", "J2", "success"))
        res.pareto.append(file)
    elif name.endswith(".jsonl") and name.startswith("theorem1"):
        lines = [ln for ln in file.read_text().splitlines() if ln.strip()]
        try:
            res.theorem1 = _concat(res.theorem1, pd.DataFrame([json.loads(ln) for ln in lines]))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{file}: not JSON lines ({exc})") from None
    elif name.endswith(".json") and name not in ("run.json", "summary.json"):
        data = _read_json(file)
        if isinstance(data, dict) and "benchmarks" in data and "machine_info" in data:
            res.benchmarks = _concat(res.benchmarks, _benchmarks(file, data))
        elif explicit:
            raise ValueError(f"{file}: not a pytest-benchmark JSON file")
    elif explicit:
        raise ValueError(f"{file}: not a result file this report reads")


def load_results(paths: Sequence[str | Path]) -> Results:
    """Every result file under ``paths``; a missing path or a malformed file raises ValueError."""
    res = Results()
    for p in map(Path, paths):
        if not p.exists():
            raise ValueError(f"{p} does not exist")
        if p.is_file():
            if p.name in ("run.json", "trajectory.csv", "summary.json"):
                p = p.parent
            else:
                _add_file(res, p, explicit=True)
                continue
        run_dirs = sorted({f.parent for f in p.rglob("run.json")} | ({p} if (p / "run.json").is_file() else set()))
        for d in run_dirs:
            run = load_run(d)
            res.runs.append(run)
            if (d / "summary.json").is_file():
                res.summaries[id(run)] = _read_json(d / "summary.json")
        for f in sorted(p.rglob("*")):
            if f.is_file() and f.parent not in run_dirs:
                _add_file(res, f, explicit=False)
    if not (res.runs or res.pareto or any(x is not None for x in (res.solves, res.scaling, res.benchmarks, res.theorem1))):
        raise ValueError("no result files found (closed-loop runs, solves.csv, scaling.csv, benchmark JSON, "
                         "theorem1*.jsonl, pareto.csv)")
    return res


def backend_of(run: Run) -> str:
    """The configuration label of a comparison run, else the solver's name."""
    return str(run.meta["label"] if "backend" in run.meta else run.meta.get("solver", run.label))


# ---------------------------------------------------------------------------- tables


def closed_loop_table(res: Results) -> pd.DataFrame:
    """One row per closed-loop run: success, time statistics, quality metrics."""
    rows = []
    for run in res.runs:
        traj = run.traj.iloc[:-1] if len(run.traj) > 1 else run.traj  # the last row holds no step
        times = traj["solve_time_s"].to_numpy(dtype=float)
        ok = traj["success"].eq(True).to_numpy()
        dt = float(run.meta.get("dt", math.nan))
        summary = res.summaries.get(id(run), {})
        rows.append({
            "scenario": run.meta.get("scenario", ""), "solver": backend_of(run),
            "steps": len(traj), "success_rate": float(ok.mean()) if len(ok) else math.nan,
            "failed_steps": int((~ok).sum()),
            "sgm_ms": 1e3 * shifted_geometric_mean(times),
            "median_ms": 1e3 * float(np.nanmedian(times)) if len(times) else math.nan,
            "p95_ms": 1e3 * float(np.nanpercentile(times, 95)) if len(times) else math.nan,
            "max_ms": 1e3 * float(np.nanmax(times)) if len(times) else math.nan,
            "median_iterations": float(np.nanmedian(traj["iterations"])) if "iterations" in traj else math.nan,
            "rt_violations": int(np.sum(times > dt)) if np.isfinite(dt) else 0,
            "rms_path_error_m": summary.get("rms_path_error_second_half"),
            "final_path_error_m": summary.get("final_path_error"),
            "mean_surge_last_5s": summary.get("mean_surge_last_5s"),
            "convergence_time_s": summary.get("convergence_time_s"),
            "max_constraint_violation": summary.get("max_constraint_violation"),
        })
    df = pd.DataFrame(rows)
    if df.empty:
        return df
    ref = df[df["solver"] == REFERENCE].set_index("scenario")["median_ms"]
    df["speedup_vs_ipopt"] = [ref.get(s, math.nan) / m if m and m > 0 else math.nan
                              for s, m in zip(df["scenario"], df["median_ms"])]
    return df


def solve_table(res: Results) -> pd.DataFrame:
    """One row per (scenario, solver, start) of the solve study."""
    if res.solves is None or res.solves.empty:
        return pd.DataFrame()
    rows = []
    for (scenario, solver, start), g in res.solves.groupby(["scenario", "solver", "start"], sort=False):
        ok = g["success"].astype(str).str.lower().eq("true")
        gap = g["objective_gap_rel"].astype(float).abs()
        rows.append({
            "scenario": scenario, "solver": solver, "start": start, "solves": len(g),
            "success_rate": float(ok.mean()),
            "sgm_ms": 1e3 * shifted_geometric_mean(g["solve_time_s"].astype(float)),
            "median_iterations": float(g["iterations"].astype(float).median()),
            "median_abs_gap": float(gap.median()) if gap.notna().any() else math.nan,
            "max_abs_gap": float(gap.max()) if gap.notna().any() else math.nan,
            "max_kkt": float(g["kkt"].astype(float).max()) if g["kkt"].notna().any() else math.nan,
            "agree_rate": float(g["agrees"].astype(str).str.lower().eq("true").mean()) if "agrees" in g else math.nan,
        })
    return pd.DataFrame(rows)


def theorem1_table(cases: pd.DataFrame) -> pd.DataFrame:
    """The Theorem 1 cases (theorem1*.jsonl, docs/validation.md), one row each."""
    def gap(d: Any) -> Any:
        return d.get("rel_dU") if isinstance(d, dict) else None

    def case(c: pd.Series) -> str:
        if c.get("cq_fails"):
            return "ε = 0 (no CQ)"
        return {True: "1 (active)", False: "2 (inactive)"}.get(c.get("active"), "—")

    return pd.DataFrame({
        "scenario": cases.get("scenario"), "solver": cases.get("backend"), "epsilon": cases.get("epsilon"),
        "case": [case(c) for _, c in cases.iterrows()], "nu": cases.get("nu"), "alpha": cases.get("alpha"),
        "kkt_ws_at_lo": cases.get("kkt_ws_at_lo"), "warm_dU": [gap(d) for d in cases.get("warm", [None] * len(cases))],
        "cold_dU": [gap(d) for d in cases.get("cold", [None] * len(cases))], "all_success": cases.get("all_success"),
    })


def benchmark_table(benchmarks: pd.DataFrame) -> pd.DataFrame:
    """pytest-benchmark medians per group, with IPOPT's median over each one's in the same group."""
    b = benchmarks.copy()
    b["median_ms"] = b["median_s"].astype(float) * 1e3
    ref = b[b["solver"] == REFERENCE].groupby(["file", "group"])["median_ms"].first()
    b["speedup_vs_ipopt"] = [ref.get((f, g), math.nan) / m if m > 0 else math.nan
                             for f, g, m in zip(b["file"], b["group"], b["median_ms"])]
    cols = ["group", "solver", "median_ms", "speedup_vs_ipopt", "rounds"] + [c for c in b.columns if c.startswith("extra_")]
    return b[cols]


def headline_table(closed: pd.DataFrame) -> pd.DataFrame:
    """Per solver, on every scenario it ran: success, shifted geometric mean, speed-up, RMS error."""
    if closed.empty:
        return closed
    cols = ["scenario", "solver", "success_rate", "sgm_ms", "median_ms", "p95_ms", "speedup_vs_ipopt", "rms_path_error_m"]
    return closed[cols].sort_values(["scenario", "sgm_ms"]).reset_index(drop=True)


# ---------------------------------------------------------------------------- rendering

COLUMN_TITLES = {
    "scenario": "scenario", "solver": "solver", "start": "start", "steps": "steps", "solves": "solves",
    "success_rate": "success", "failed_steps": "failed", "sgm_ms": "sgm [ms]", "median_ms": "median [ms]",
    "p95_ms": "p95 [ms]", "max_ms": "max [ms]", "median_iterations": "iterations (median)",
    "rt_violations": "> dt", "rms_path_error_m": "RMS path error, t ≥ T/2 [m]",
    "final_path_error_m": "final path error [m]", "mean_surge_last_5s": "surge, last 5 s [m/s]",
    "convergence_time_s": "converged at [s]", "max_constraint_violation": "max bound violation",
    "speedup_vs_ipopt": "speed-up vs ipopt (median)", "median_abs_gap": "|objective gap| median",
    "max_abs_gap": "|objective gap| max", "rounds": "rounds", "max_kkt": "KKT residual max", "agree_rate": "agrees",
    "horizon": "N", "median_step_s": "median [ms]", "p95_step_s": "p95 [ms]", "slope": "slope",
    "epsilon": "ε", "case": "case", "nu": "ν", "alpha": "α", "kkt_ws_at_lo": "KKT of WS at LO",
    "warm_dU": "warm ΔU", "cold_dU": "cold ΔU", "all_success": "all solves ok",
}


def format_cell(column: str, value: Any) -> str:
    """The text of one table cell (shared by the HTML and Markdown renderings)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    if column in ("success_rate", "agree_rate"):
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
        if column in ("max_abs_gap", "median_abs_gap", "max_kkt", "max_constraint_violation", "kkt_ws_at_lo",
                      "warm_dU", "cold_dU") or (v != 0 and abs(v) < 1e-3):
            return f"{v:.2e}"
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.3e}"
    return str(value)


def _cells(df: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    head = [COLUMN_TITLES.get(c, c) for c in df.columns]
    body = [[format_cell(c, row[c]) for c in df.columns] for _, row in df.iterrows()]
    return head, body


def html_table(df: pd.DataFrame) -> str:
    head, body = _cells(df)
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    rows = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
    return f'<table><thead><tr>{th}</tr></thead><tbody>{rows}</tbody></table>'


def markdown_table(df: pd.DataFrame) -> str:
    head, body = _cells(df)
    esc = lambda s: s.replace("|", "\\|")  # noqa: E731
    lines = ["| " + " | ".join(map(esc, head)) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(map(esc, r)) + " |" for r in body]
    return "\n".join(lines)


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
h1{font-size:1.6em}h2{margin-top:2em;border-bottom:1px solid #ddd}h3{margin-top:1.4em}
table{border-collapse:collapse;margin:0.8em 0;font-size:0.9em}
th,td{border:1px solid #ccc;padding:0.25em 0.6em;text-align:right}th{background:#f3f3f3}
td:first-child,td:nth-child(2),th:first-child,th:nth-child(2){text-align:left}
tbody tr:nth-child(even){background:#fafafa}
figure{margin:1em 0}figure img{max-width:min(100%,960px);border:1px solid #eee}figcaption{font-size:0.9em;color:#555}
.note{color:#555;font-size:0.92em}code{background:#f3f3f3;padding:0 0.2em}
"""


class _Doc:
    """The report built once, rendered twice: HTML (figures embedded) and Markdown (figures linked)."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.html: list[str] = []
        self.md: list[str] = []

    def heading(self, text: str, level: int = 2) -> None:
        self.html.append(f"<h{level}>{html.escape(text)}</h{level}>")
        self.md.append(f"{'#' * level} {text}\n")

    def para(self, text: str, note: bool = False) -> None:
        cls = ' class="note"' if note else ""
        self.html.append(f"<p{cls}>{html.escape(text)}</p>")
        self.md.append(text + "\n")

    def table(self, df: pd.DataFrame) -> None:
        if df.empty:
            self.para("(no rows)", note=True)
            return
        self.html.append(html_table(df))
        self.md.append(markdown_table(df) + "\n")

    def figure(self, png: Path, caption: str) -> None:
        data = base64.b64encode(png.read_bytes()).decode("ascii")
        self.html.append(f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(caption)}">'
                         f"<figcaption>{html.escape(caption)}</figcaption></figure>")
        self.md.append(f"![{caption}]({png.relative_to(self.out).as_posix()})\n")


def _environment(doc: _Doc, env: dict | None) -> None:
    doc.heading("Environment")
    if not env:
        doc.para("No environment.json among the inputs: the machine that produced these numbers is not recorded.", note=True)
        return
    packages = ", ".join(f"{k} {v}" for k, v in (env.get("packages") or {}).items() if v)
    rows = pd.DataFrame([
        {"item": "date (UTC)", "value": env.get("date_utc")},
        {"item": "CPU", "value": f"{env.get('cpu_model')} ({env.get('cpu_count')} cores, {env.get('affinity_cpus')} usable)"},
        {"item": "platform", "value": env.get("platform")},
        {"item": "Python", "value": env.get("python")},
        {"item": "packages", "value": packages},
        {"item": "git commit", "value": f"{env.get('git_commit')}{' (uncommitted changes)' if env.get('git_dirty') else ''}"},
    ])
    doc.table(rows)


def _slopes_table(scaling: pd.DataFrame, slopes: dict[str, float]) -> pd.DataFrame:
    wide = scaling.pivot_table(index="solver", columns="horizon", values="median_step_s", sort=False)
    wide = (wide * 1e3).reset_index()
    wide.columns = ["solver"] + [f"N = {int(c)} [ms]" for c in wide.columns[1:]]
    wide["slope"] = [slopes.get(s, math.nan) for s in wide["solver"]]
    return wide


def write_report(res: Results, out: str | Path, title: str = "mompc-bench: solver comparison") -> dict:
    """Write DIR/index.html, DIR/README.md, DIR/figures/*.png and DIR/tables/*.csv; returns the headline rows."""
    out = Path(out)
    figs, tables = out / "figures", out / "tables"
    figs.mkdir(parents=True, exist_ok=True)
    tables.mkdir(parents=True, exist_ok=True)
    doc = _Doc(out)
    closed = closed_loop_table(res)
    solves = solve_table(res)
    headline = headline_table(closed)

    doc.heading(title, 1)
    doc.para("Multi-objective MPC path following of an AUV (Shen, Shi, Buckham, IEEE TCST): every backend "
             "solves the same discrete-time problem. Definitions: success = successful steps (or solves) over "
             f"all; sgm = shifted geometric mean of the per-step solve time with shift {SHIFT_S * 1e3:g} ms, over every "
             "step, failed steps at their measured time; > dt = steps whose solve took longer than the sampling "
             "period; objective gap = (f − f_ref)/max(1, |f_ref|) against ipopt at tol 1e-10 on the same problem; "
             "KKT residual computed from the problem (projected gradient, bound and objective-bound multipliers), "
             "not taken from the solver.", note=True)
    doc.heading("Headline")
    doc.table(headline)
    headline.to_csv(tables / "headline.csv", index=False)
    if not closed.empty:
        closed.to_csv(tables / "closed_loop.csv", index=False)
    if not solves.empty:
        solves.to_csv(tables / "solves.csv", index=False)

    for scenario in dict.fromkeys(r.meta.get("scenario", "") for r in res.runs):
        runs = [r for r in res.runs if r.meta.get("scenario", "") == scenario]
        for r in runs:
            r.label = backend_of(r)
        doc.heading(f"Scenario {scenario}: closed loop")
        doc.table(closed[closed["scenario"] == scenario].drop(columns="scenario"))
        sub = solves[solves["scenario"] == scenario].drop(columns="scenario") if not solves.empty else solves
        if not sub.empty:
            doc.heading(f"Scenario {scenario}: single solves against the reference", 3)
            doc.para("At states every 20 steps of the reference closed loop; cold = the nominal start, warm = the "
                     "reference's solution at the previous step, shifted, with its multipliers. 'agrees': objective "
                     "gap within the backend's stated tolerance (1e-6; 1e-3 for the log-barrier PMP backends; "
                     "1e-4 for OSQP).", note=True)
            doc.table(sub)
        slug = "".join(c if c.isalnum() or c in "-_" else "_" for c in scenario)
        for fn, name, caption in (
            (plot_paths, "paths", "Path and trajectories (Fig. 1 / Fig. 4), one per backend"),
            (plot_surge, "surge", "Surge velocity (Fig. 2 / Fig. 5)"),
            (plot_inputs_overlay, "inputs", "Inputs with their bounds (Fig. 3 / Fig. 6)"),
            (plot_values_overlay, "values", "J1 (J1* under LO) and J2 of the applied plans (Fig. 7)"),
            (plot_solve_times, "solve_times", "Solve time per step, distribution per backend"),
        ):
            png = figs / f"{slug}_{name}.png"
            fn(runs, png, f"{scenario}: {caption.split(' (')[0].lower()}")
            doc.figure(png, f"{scenario}: {caption}")

    if res.scaling is not None and not res.scaling.empty:
        doc.heading("Scaling with the horizon N")
        doc.para("Median solve time per warm closed-loop step (steps 6-30 of the paper's WS scenario) over N; "
                 "slope = least-squares fit of log t on log N.", note=True)
        for scenario, g in res.scaling.groupby("scenario", sort=False):
            png = figs / f"scaling_{scenario}.png"
            slopes = plot_scaling(g, png, f"{scenario}: solve time over the horizon")
            doc.table(_slopes_table(g, slopes))
            if "status" in g:
                for _, row in g[g["status"].fillna("").astype(str) != ""].iterrows():
                    doc.para(f"{row['solver']} at N = {int(row['horizon'])}: {row['status']}", note=True)
            doc.figure(png, f"{scenario}: median warm step time over N (log-log)")

    if res.benchmarks is not None and not res.benchmarks.empty:
        doc.heading("pytest-benchmark runs")
        doc.table(benchmark_table(res.benchmarks))

    if res.theorem1 is not None and not res.theorem1.empty:
        doc.heading("Theorem 1: WS/LO dual-weight equivalence")
        doc.para("At the scenario's initial state: LO stage 1, stage 2 with δ = J1* + ε, α = ν/(1+ν); 'KKT of WS at "
                 "LO' is the WS KKT residual at the LO solution computed from the problem; 'warm/cold ΔU' are "
                 "‖U_WS − U_LO‖/‖U_LO‖ of WS started at the LO point and from the nominal start. ε = 0 is the case "
                 "where no constraint qualification holds.", note=True)
        doc.table(theorem1_table(res.theorem1))
    for i, csv_file in enumerate(res.pareto):
        png = plot_pareto(csv_file, figs / f"pareto_{i}.png")
        doc.heading("Pareto front (Remark 2)")
        doc.figure(Path(png), "The LO ε-sweep (through ν, α = ν/(1+ν)) and the WS α-sweep in the (J1, J2) plane")

    _environment(doc, res.environment)
    page = ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
            + "\n".join(doc.html) + "</body></html>\n")
    (out / "index.html").write_text(page, encoding="utf-8")
    (out / "README.md").write_text("\n".join(doc.md), encoding="utf-8")
    return {"headline": headline.to_dict("records")}
