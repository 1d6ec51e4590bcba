"""REPRODUCTION.md and the Section VI figures, from the files ``mompc reproduce`` wrote.

Reads only result files (through :mod:`reports.read`): ``claims.csv``, ``experiments.csv``,
``pareto.csv`` and ``runs/<label>/``. Every number in the prose is computed from them: the
thrust that holds the surge reference comes from the run's ``vehicle`` and ``u_ref`` in
run.json (:func:`holding_thrust`), the ε of each experiment from experiments.csv.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import pandas as pd

from reports.figures import load_run, plot_inputs, plot_paths, plot_solve_times, plot_surge, plot_value_functions
from reports.outpaths import OutDir
from reports.pareto import plot_pareto
from reports.read import CLAIMS, EXPERIMENTS, RUN, SUMMARY, read_json, read_table
from reports.render import markdown_table, plain

BETA_LABELS = ("beta0.1", "beta1", "beta10")
PRESETS = ("paper", "authors")


def holding_thrust(vehicle: Mapping[str, Any], u: float) -> float:
    """The surge thrust that holds the surge speed ``u`` in steady state: X_u u + D_u u |u| [N]."""
    return float(vehicle["X_u"]) * u + float(vehicle["D_u"]) * u * abs(u)


def _figures(out: OutDir) -> list[tuple[str, str]]:
    made = []
    for conv in PRESETS:
        ws = [load_run(out.path("runs", f"ws-{conv}-{b}")) for b in BETA_LABELS]
        lo = load_run(out.path("runs", f"lo-{conv}"))
        specs = [
            (f"fig1_ws_paths_{conv}.png", plot_paths, ws, f"Fig. 1: WS-MOMPC paths ({conv} conventions)"),
            (f"fig2_ws_surge_{conv}.png", plot_surge, ws[1], f"Fig. 2: WS-MOMPC surge, β = 1 ({conv})"),
            (f"fig3_ws_inputs_{conv}.png", plot_inputs, ws[1], f"Fig. 3: WS-MOMPC inputs, β = 1 ({conv})"),
            (f"fig4_lo_path_{conv}.png", plot_paths, lo, f"Fig. 4: LO-MOMPC path ({conv})"),
            (f"fig5_lo_surge_{conv}.png", plot_surge, lo, f"Fig. 5: LO-MOMPC surge ({conv})"),
            (f"fig6_lo_inputs_{conv}.png", plot_inputs, lo, f"Fig. 6: LO-MOMPC inputs ({conv})"),
            (f"fig7_lo_values_{conv}.png", plot_value_functions, lo, f"Fig. 7: LO-MOMPC optimal values ({conv})"),
        ]
        for name, fn, arg, title in specs:
            fn(arg, out.path("figures", name), title)
            made.append((title, f"figures/{name}"))
    runs = [load_run(p.parent) for p in sorted(out.path("runs").glob("*/run.json"))]
    plot_solve_times(runs, out.path("figures", "solve_times.png"), "Solve time per closed-loop step")
    made.append(("Solve time per closed-loop step", "figures/solve_times.png"))
    if out.path("pareto.csv").is_file():
        plot_pareto(out.path("pareto.csv"), out.path("figures", "pareto.png"))
        made.append(("Remark 2: the LO ε-sweep and the WS α-sweep on one Pareto front (paper preset, t = 0)",
                     "figures/pareto.png"))
    return made


def _thrust_clause(meta: Mapping[str, Any]) -> str:
    u_r = float(meta["u_ref"])
    vehicle = meta.get("vehicle")
    if not vehicle:
        return (f"holding u_r = {u_r:g} m/s takes the thrust F_u = X_u u_r + D_u u_r|u_r| (the vehicle parameters "
                "are not recorded in this run's run.json, so the report does not state its value)")
    return (f"holding u_r = {u_r:g} m/s takes F_u = X_u u_r + D_u u_r|u_r| = {holding_thrust(vehicle, u_r):.0f} N "
            f"of thrust (X_u = {float(vehicle['X_u']):g} kg/s, D_u = {float(vehicle['D_u']):g} kg/m, from run.json)")


def findings(experiments: pd.DataFrame, metas: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Plain statements of what the experiments show, with their numbers (``metas``: run.json per label)."""
    e = experiments.set_index("run")

    def surge(run: str) -> str:
        return f"{float(e.loc[run, 'mean_surge_last_5s']):.3f} m/s"

    def incs(run: str) -> str:
        v = e.loc[run, "J1_star_increases"]
        return "—" if pd.isna(v) else str(int(v))

    def eps(run: str) -> str:
        return str(e.loc[run, "epsilon"])

    lines = []
    if {"ws-paper-beta1", "ws-paper-beta1-feedforward"} <= set(e.index) and "ws-paper-beta1" in metas:
        lines.append(
            f"- **WS surge (paper preset).** With the input penalty ‖ω‖²_R as printed, the surge settles at "
            f"{surge('ws-paper-beta1')} instead of u_r = {float(metas['ws-paper-beta1']['u_ref']):g} m/s: "
            f"{_thrust_clause(metas['ws-paper-beta1'])}, which ‖ω‖²_R charges against J2's speed term. Penalising "
            f"ω − ω_ref instead (the authors' code, one switch, `input_reference = \"feedforward\"`) gives "
            f"{surge('ws-paper-beta1-feedforward')}.")
    if {"lo-paper", "lo-paper-epsrel1", "lo-paper-eps100"} <= set(e.index):
        lines.append(
            f"- **LO surge (paper preset).** Stage 1 minimises J1 alone, and with ‖ω‖²_R in J1 the cheapest way "
            f"to stay on the path is to slow down; a relative ε vanishes with J1*, so stage 2 cannot buy the speed "
            f"back: surge {surge('lo-paper')} at ε = {eps('lo-paper')}, {surge('lo-paper-epsrel1')} at ε = "
            f"{eps('lo-paper-epsrel1')}. An absolute ε = {eps('lo-paper-eps100')} gives {surge('lo-paper-eps100')}, "
            f"at the price of {incs('lo-paper-eps100')} increases of J1*.")
    authors_lo = [r for r in e.index if str(r).startswith("lo-authors")]
    if authors_lo:
        counts = {r: e.loc[r, "J1_star_increases"] for r in authors_lo}
        fewest = min(authors_lo, key=lambda r: (pd.isna(counts[r]), 0 if pd.isna(counts[r]) else int(counts[r])))
        monotone = (f"Only ε = {eps(fewest)} keeps J1* monotone." if incs(fewest) == "0"
                    else f"None of these ε keeps J1* monotone (fewest increases: {incs(fewest)}).")
        cases = "; ".join(f"ε = {eps(r)}: surge {surge(r)}, J1* up in {incs(r)} steps" for r in authors_lo)
        lines.append(
            f"- **LO (authors preset): speed against monotone J1*.** {cases}. {monotone} The plain LO problem (18) "
            f"has no terminal ingredients, so Theorem 3's monotonicity is not promised for it: the error-dynamics "
            f"formulation (30) with Theorem 3's ε rule is the one that claims it.")
    return lines


def _by_backend(claims: pd.DataFrame) -> list[str]:
    """Claims × backends: the measured value and the verdict of every backend that ran them."""
    solvers = list(dict.fromkeys(claims["solver"]))
    if len(solvers) < 2:
        return []
    verdict = claims["holds"].str.replace("**", "", regex=False)
    cell = claims.assign(v=claims["measured"].fillna("").astype(str) + " (" + verdict + ")")
    wide = cell.pivot_table(index=["claim", "conventions"], columns="solver", values="v", aggfunc="first", sort=False)
    wide = wide[solvers].reset_index()
    counts = ", ".join(f"{s}: {int((claims[claims['solver'] == s]['holds'] == 'holds').sum())} of "
                       f"{int((claims['solver'] == s).sum())}" for s in solvers)
    return ["## Claims by backend", "", f"Claims that hold: {counts}.", "", markdown_table(plain(wide)), ""]


def _fmt(value: Any, spec: str, scale: float = 1.0) -> str:
    return "—" if value is None else format(scale * float(value), spec)


def _run_rows(out: OutDir) -> tuple[pd.DataFrame, dict[str, dict]]:
    """The table of runs, and run.json per label."""
    rows, metas = [], {}
    for run_json in sorted(out.path("runs").glob("*/run.json")):
        meta = read_json(run_json, RUN)
        s = read_json(run_json.parent / "summary.json", SUMMARY)
        label = str(meta.get("label") or run_json.parent.name)
        metas[label] = meta
        rows.append({
            "run": label, "solver": meta.get("solver", "—"), "steps": s.get("steps"), "failed": s.get("failed_steps"),
            "final path error [m]": _fmt(s.get("final_path_error"), ".2e"),
            "mean surge last 5 s [m/s]": _fmt(s.get("mean_surge_last_5s"), ".3f"),
            "median solve [ms]": _fmt(s.get("median_solve_time_s"), ".2f", 1e3),
            "p95 solve [ms]": _fmt(s.get("p95_solve_time_s"), ".2f", 1e3),
            "max solve [ms]": _fmt(s.get("max_solve_time_s"), ".2f", 1e3),
        })
    return pd.DataFrame(rows), metas


def _claims(out: OutDir, metas: Mapping[str, Mapping[str, Any]]) -> pd.DataFrame:
    """claims.csv, holds as words; a file without a solver column gets the backend of the runs' run.json."""
    claims = read_table(out.path("claims.csv"), CLAIMS)
    if "solver" not in claims.columns:
        solvers = list(dict.fromkeys(str(m.get("solver") or "—") for m in metas.values()))
        claims.insert(0, "solver", solvers[0] if len(solvers) == 1 else "the primary backend (not recorded)")
    words = claims["holds"].astype(object).map({True: "holds", False: "**does not hold**"}).fillna("—")
    return claims.assign(holds=words.astype(str))


def write_reproduction_report(out: str | Path) -> Path:
    """Write ``out/REPRODUCTION.md`` and ``out/figures/*.png`` from the files under ``out``; returns the report."""
    od = OutDir(out)
    experiments = read_table(od.path("experiments.csv"), EXPERIMENTS)
    runs, metas = _run_rows(od)
    claims = _claims(od, metas)
    figures = _figures(od)
    primary = claims["solver"].iloc[0] if len(claims) else "—"
    main = claims[claims["solver"] == primary]
    held = int((main["holds"] == "holds").sum())
    text = [
        "# Reproduction of Section VI",
        "",
        f"{held} of {len(main)} claim checks hold with {primary}. Each claim is measured under the paper's text "
        "conventions (`paper`) and the authors' published code conventions (`authors`); the criteria state every "
        "threshold.",
        "",
        "## Claims",
        "",
        markdown_table(plain(main.drop(columns="solver"))),
        "",
        *_by_backend(claims),
        "## What explains the mismatches",
        "",
        *findings(experiments, metas),
        "",
        markdown_table(plain(experiments)),
        "",
        "## Runs",
        "",
        markdown_table(plain(runs)),
        "",
        "## Figures",
        "",
        *[f"![{title}]({path})\n" for title, path in figures],
    ]
    report = od.path("REPRODUCTION.md")
    report.write_text("\n".join(text), encoding="utf-8")
    return report
