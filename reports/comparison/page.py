"""Rendering the comparison: one list of blocks, rendered twice.

``DIR/index.html`` comes from the jinja2 template ``reports/templates/report.html.j2``
(autoescaped; figures embedded as base64, so the page opens from disk on its own) and
``DIR/README.md`` from the same blocks with the figures linked. Every output path goes
through :class:`reports.outpaths.OutDir`: names from the result files become slugs, and
nothing is written outside ``DIR``.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Callable, Mapping

import jinja2
import pandas as pd
from markupsafe import Markup

from reports.comparison import notes
from reports.comparison.data import Results
from reports.comparison.tables import (
    SHIFT_S, benchmark_table, closed_loop_table, headline_table, reference_labels, slopes_table, solve_table,
    theorem1_table,
)
from reports.figures import plot_inputs, plot_paths, plot_scaling, plot_solve_times, plot_surge, plot_value_functions
from reports.outpaths import OutDir, write_text
from reports.pareto import plot_pareto
from reports.render import formatted, html_table, markdown_table
from reports.runs import Run

TEMPLATE = "report.html.j2"
FIGURES: tuple[tuple[Callable, str, str], ...] = (
    (plot_paths, "paths", "Path and trajectories (Fig. 1 / Fig. 4), one per backend"),
    (plot_surge, "surge", "Surge velocity (Fig. 2 / Fig. 5)"),
    (plot_inputs, "inputs", "Inputs with their bounds (Fig. 3 / Fig. 6)"),
    (plot_value_functions, "values", "J1 (J1* under LO) and J2 of the applied plans (Fig. 7)"),
    (plot_solve_times, "solve_times", "Solve time per step, distribution per backend"),
)


@dataclass
class Block:
    kind: str  # "heading", "para", "table" or "figure"
    text: str = ""
    level: int = 2
    note: bool = False
    cells: pd.DataFrame | None = None  # a table's formatted cells
    png: Path | None = None

    @property
    def html(self) -> Markup:
        return Markup(html_table(self.cells))  # to_html escaped every cell

    @property
    def data(self) -> str:
        return base64.b64encode(self.png.read_bytes()).decode("ascii")


@lru_cache(maxsize=1)
def _environment() -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.PackageLoader("reports", "templates"), autoescape=True,
                              undefined=jinja2.StrictUndefined, keep_trailing_newline=True)


class Doc:
    """The report's blocks; :meth:`html` and :meth:`markdown` render them."""

    def __init__(self, out: OutDir) -> None:
        self.out = out
        self.blocks: list[Block] = []

    def heading(self, text: str, level: int = 2) -> None:
        self.blocks.append(Block("heading", text, level=level))

    def para(self, text: str | None, note: bool = False) -> None:
        if text:
            self.blocks.append(Block("para", text, note=note))

    def table(self, df: pd.DataFrame, titles: Mapping[str, str] | None = None) -> None:
        if df.empty:
            self.para("(no rows)", note=True)
        else:
            self.blocks.append(Block("table", cells=formatted(df, titles)))

    def figure(self, png: Path, caption: str) -> None:
        self.blocks.append(Block("figure", caption, png=png))

    def html(self, title: str) -> str:
        return _environment().get_template(TEMPLATE).render(title=title, blocks=self.blocks)

    def markdown(self) -> str:
        out = []
        for b in self.blocks:
            if b.kind == "heading":
                out.append(f"{'#' * b.level} {b.text}\n")
            elif b.kind == "para":
                out.append(b.text + "\n")
            elif b.kind == "table":
                out.append(markdown_table(b.cells) + "\n")
            else:
                out.append(f"![{b.text}]({b.png.relative_to(self.out.root).as_posix()})\n")
        return "\n".join(out)


def _speedup_title(labels: list[str]) -> dict[str, str]:
    return {"speedup_vs_reference": f"speed-up vs {notes.names(labels) if labels else 'reference'} (median)"}


def _intro(doc: Doc, res: Results, title: str) -> None:
    ref = notes.reference_phrase(notes.reference_names(res.runs, res.benchmarks))
    doc.heading(title, 1)
    doc.para("Multi-objective MPC path following of an AUV (Shen, Shi, Buckham, IEEE TCST): every backend "
             "solves the same discrete-time problem. Definitions: success = successful steps (or solves) over "
             f"all; sgm = shifted geometric mean of the per-step solve time with shift {SHIFT_S * 1e3:g} ms, over every "
             "step, failed steps at their measured time; > dt = steps whose solve took longer than the sampling "
             "period; QP solver = the time inside the QP solver's own calls (where a backend reports it), median "
             "per step, and its share of the step's solve time (median per step); "
             f"speed-up = the median of {ref} over the backend's; objective gap = (f − f_ref)/max(1, |f_ref|) "
             f"against {ref}, solved at a tight tolerance on the same problem; KKT residual computed from the problem "
             "(projected gradient, bound and objective-bound multipliers), not taken from the solver.", note=True)


def _closed_loops(doc: Doc, runs: list[Run], closed: pd.DataFrame, scenario: str) -> None:
    rows = closed[closed["scenario"] == scenario].drop(columns="scenario")
    if rows["reference"].isna().all():  # not recorded: the note below says so
        rows = rows.drop(columns="reference")
    if rows["run_status"].fillna("completed").eq("completed").all():
        rows = rows.drop(columns="run_status")  # shown only where a guard ended a run
    if rows["qp_solver_ms"].isna().all():
        rows = rows.drop(columns=["qp_solver_ms", "qp_solver_share"])  # no backend here reports its QP solver's time
    doc.heading(f"Scenario {scenario}: closed loop")
    doc.para(notes.missing_reference(runs), note=True)
    doc.table(rows, _speedup_title(reference_labels(rows)))


def _single_solves(doc: Doc, res: Results, runs: list[Run], solves: pd.DataFrame, scenario: str) -> None:
    sub = solves[solves["scenario"] == scenario] if not solves.empty else solves
    if sub.empty:
        return
    doc.heading(f"Scenario {scenario}: single solves against the reference", 3 if runs else 2)
    raw = res.solves[res.solves["scenario"] == scenario]
    doc.para(f"{notes.solve_states(raw)}; cold = the nominal start, warm = the reference's solution at the "
             "previous step, shifted, with its multipliers. " + notes.tolerance_sentence(raw, runs), note=True)
    doc.table(sub.drop(columns="scenario"))


def _figures(doc: Doc, runs: list[Run], scenario: str) -> None:
    name = doc.out.slug(scenario)
    for fn, kind, caption in FIGURES:
        png = doc.out.path("figures", f"{name}_{kind}.png")
        fn(runs, png, f"{scenario}: {caption.split(' (')[0].lower()}")
        doc.figure(png, f"{scenario}: {caption}")


def _scenarios(doc: Doc, res: Results, closed: pd.DataFrame, solves: pd.DataFrame) -> None:
    """Per scenario (of the runs, then of the solve study): closed loops, single solves, figures."""
    names = [r.scenario for r in res.runs] + (list(solves["scenario"].astype(str)) if not solves.empty else [])
    for scenario in dict.fromkeys(names):
        runs = [replace(r, label=r.config_label) for r in res.runs if r.scenario == scenario]
        if runs:
            _closed_loops(doc, runs, closed, scenario)
        _single_solves(doc, res, runs, solves, scenario)
        if runs:
            _figures(doc, runs, scenario)


def _scaling(doc: Doc, scaling: pd.DataFrame | None) -> None:
    if scaling is None or scaling.empty:
        return
    doc.heading("Scaling with the horizon N")
    doc.para(notes.scaling_sentence(scaling), note=True)
    for scenario, g in scaling.groupby("scenario", sort=False):
        png = doc.out.path("figures", f"scaling_{doc.out.slug(str(scenario))}.png")
        slopes = plot_scaling(g, png, f"{scenario}: solve time over the horizon")
        doc.table(slopes_table(g, slopes))
        if "status" in g:
            for _, row in g[g["status"].notna()].iterrows():
                doc.para(f"{row['solver']} at N = {row['horizon']}: {row['status']}", note=True)
        doc.figure(png, f"{scenario}: median warm step time over N (log-log)")


def _benchmarks(doc: Doc, benchmarks: pd.DataFrame | None) -> None:
    if benchmarks is None or benchmarks.empty:
        return
    table = benchmark_table(benchmarks)
    if table["reference"].isna().all():  # not recorded: the note below says so
        table = table.drop(columns="reference")
    doc.heading("pytest-benchmark runs")
    doc.para(notes.missing_benchmark_reference(benchmarks), note=True)
    doc.table(table, _speedup_title(reference_labels(table)))


def _theorem1(doc: Doc, cases: pd.DataFrame | None) -> None:
    if cases is None or cases.empty:
        return
    doc.heading("Theorem 1: WS/LO dual-weight equivalence")
    doc.para("At the scenario's initial state: LO stage 1, stage 2 with δ = J1* + ε, α = ν/(1+ν); 'KKT of WS at "
             "LO' is the WS KKT residual at the LO solution computed from the problem; 'warm/cold ΔU' are "
             "‖U_WS − U_LO‖/‖U_LO‖ of WS started at the LO point and from the nominal start. ε = 0 is the case "
             "where no constraint qualification holds.", note=True)
    doc.table(theorem1_table(cases))


def _pareto(doc: Doc, files: list[Path]) -> None:
    for i, csv_file in enumerate(files):
        png = plot_pareto(csv_file, doc.out.path("figures", f"pareto_{i}.png"))
        doc.heading("Pareto front (Remark 2)")
        doc.figure(Path(png), "The LO ε-sweep (through ν, α = ν/(1+ν)) and the WS α-sweep in the (J1, J2) plane")


def _machine(doc: Doc, env: dict | None) -> None:
    doc.heading("Environment")
    if not env:
        doc.para("No environment.json among the inputs: the machine that produced these numbers is not recorded.",
                 note=True)
        return
    packages = ", ".join(f"{k} {v}" for k, v in (env.get("packages") or {}).items() if v)
    dirty = " (uncommitted changes)" if env.get("git_dirty") else ""
    doc.table(pd.DataFrame([
        {"item": "date (UTC)", "value": env.get("date_utc")},
        {"item": "CPU", "value": f"{env.get('cpu_model')} ({env.get('cpu_count')} cores, "
                                 f"{env.get('affinity_cpus')} usable)"},
        {"item": "platform", "value": env.get("platform")},
        {"item": "Python", "value": env.get("python")},
        {"item": "packages", "value": packages},
        {"item": "git commit", "value": f"{env.get('git_commit')}{dirty}"},
    ]))


def write_report(res: Results, out: str | Path, title: str = "mompc-bench: solver comparison") -> dict:
    """Write DIR/index.html, DIR/README.md, DIR/figures/*.png and DIR/tables/*.csv; returns the headline rows."""
    doc = Doc(OutDir(out))
    doc.out.path("figures").mkdir(parents=True, exist_ok=True)
    doc.out.path("tables").mkdir(parents=True, exist_ok=True)
    closed, solves = closed_loop_table(res), solve_table(res)
    headline = headline_table(closed)
    _intro(doc, res, title)
    doc.heading("Headline")
    if headline.empty:
        doc.para("No closed-loop runs among the inputs.", note=True)
    else:
        doc.table(headline, _speedup_title(reference_labels(closed)))
    headline.to_csv(doc.out.path("tables", "headline.csv"), index=False)
    for name, table in (("closed_loop", closed), ("solves", solves)):
        if not table.empty:
            table.to_csv(doc.out.path("tables", f"{name}.csv"), index=False)
    _scenarios(doc, res, closed, solves)
    _scaling(doc, res.scaling)
    _benchmarks(doc, res.benchmarks)
    _theorem1(doc, res.theorem1)
    _pareto(doc, res.pareto)
    _machine(doc, res.environment)
    write_text(doc.out.path("index.html"), doc.html(title))
    write_text(doc.out.path("README.md"), doc.markdown())
    return {"headline": headline.to_dict("records")}
