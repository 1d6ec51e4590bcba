"""REPRODUCTION.md and the Section VI figures, from the files ``mompc reproduce`` wrote.

Reads only result files: ``claims.csv``, ``experiments.csv``, ``pareto.csv`` and ``runs/<label>/``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from reports.pareto import plot_pareto
from reports.figures import load_run, plot_inputs, plot_paths, plot_solve_times, plot_surge, plot_value_functions

BETA_LABELS = ("beta0.1", "beta1", "beta10")


def _markdown_table(df: pd.DataFrame) -> str:
    # A "|" inside a cell (|ū − u_r|) would end the cell: escape it.
    cells = df.map(lambda v: "" if pd.isna(v) else str(v).replace("|", "\\|"))
    lines = ["| " + " | ".join(cells.columns) + " |", "|" + "---|" * len(cells.columns)]
    lines += ["| " + " | ".join(row) + " |" for row in cells.itertuples(index=False)]
    return "\n".join(lines)


def _figures(out: Path) -> list[tuple[str, str]]:
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    made = []
    for conv in ("paper", "authors"):
        ws = [load_run(out / "runs" / f"ws-{conv}-{b}") for b in BETA_LABELS]
        lo = load_run(out / "runs" / f"lo-{conv}")
        specs = [
            (f"fig1_ws_paths_{conv}.png", plot_paths, ws, f"Fig. 1: WS-MOMPC paths ({conv} conventions)"),
            (f"fig2_ws_surge_{conv}.png", plot_surge, [ws[1]], f"Fig. 2: WS-MOMPC surge, β = 1 ({conv})"),
            (f"fig3_ws_inputs_{conv}.png", plot_inputs, ws[1], f"Fig. 3: WS-MOMPC inputs, β = 1 ({conv})"),
            (f"fig4_lo_path_{conv}.png", plot_paths, [lo], f"Fig. 4: LO-MOMPC path ({conv})"),
            (f"fig5_lo_surge_{conv}.png", plot_surge, [lo], f"Fig. 5: LO-MOMPC surge ({conv})"),
            (f"fig6_lo_inputs_{conv}.png", plot_inputs, lo, f"Fig. 6: LO-MOMPC inputs ({conv})"),
            (f"fig7_lo_values_{conv}.png", plot_value_functions, lo, f"Fig. 7: LO-MOMPC optimal values ({conv})"),
        ]
        for name, fn, arg, title in specs:
            fn(arg, fig_dir / name, title)
            made.append((title, f"figures/{name}"))
    runs = [load_run(p.parent) for p in sorted((out / "runs").glob("*/run.json"))]
    plot_solve_times(runs, fig_dir / "solve_times.png", "Solve time per closed-loop step")
    made.append(("Solve time per closed-loop step", "figures/solve_times.png"))
    if (out / "pareto.csv").is_file():
        plot_pareto(out / "pareto.csv", fig_dir / "pareto.png")
        made.append(("Remark 2: the LO ε-sweep and the WS α-sweep on one Pareto front (paper preset, t = 0)",
                     "figures/pareto.png"))
    return made


def _findings(experiments: pd.DataFrame) -> list[str]:
    """Plain statements of what the experiments show, with their numbers."""
    e = experiments.set_index("run")

    def surge(run: str) -> str:
        return f"{float(e.loc[run, 'mean_surge_last_5s']):.3f} m/s"

    def incs(run: str) -> str:
        return str(e.loc[run, "J1_star_increases"])

    lines = []
    if {"ws-paper-beta1", "ws-paper-beta1-feedforward"} <= set(e.index):
        lines.append(
            f"- **WS surge (paper preset).** With the input penalty ‖ω‖²_R as printed, the surge settles at "
            f"{surge('ws-paper-beta1')} instead of u_r = 1 m/s: holding 1 m/s takes F_u = X_u + D_u = 268 N of "
            f"thrust (Falcon preset), which ‖ω‖²_R charges against J2's speed term. Penalising ω − ω_ref instead (the authors' code, one switch, "
            f"`input_reference = \"feedforward\"`) gives {surge('ws-paper-beta1-feedforward')}.")
    if {"lo-paper", "lo-paper-eps100"} <= set(e.index):
        lines.append(
            f"- **LO surge (paper preset).** Stage 1 minimises J1 alone, and with ‖ω‖²_R in J1 the cheapest way "
            f"to stay on the path is to slow down; a relative ε vanishes with J1*, so stage 2 cannot buy the speed "
            f"back: surge {surge('lo-paper')} at ε = 0.01 J1*, {surge('lo-paper-epsrel1')} at ε = J1*. An absolute "
            f"ε = 100 gives {surge('lo-paper-eps100')}, at the price of {incs('lo-paper-eps100')} increases of J1*.")
    authors_lo = [r for r in e.index if r.startswith("lo-authors")]
    if authors_lo:
        fewest = min(authors_lo, key=lambda r: int(e.loc[r, "J1_star_increases"]))
        monotone = (f"Only ε = {e.loc[fewest, 'epsilon']} keeps J1* monotone." if incs(fewest) == "0"
                    else f"None of these ε keeps J1* monotone (fewest increases: {incs(fewest)}).")
        cases = "; ".join(f"ε = {e.loc[r, 'epsilon']}: surge {surge(r)}, J1* up in {incs(r)} steps" for r in authors_lo)
        lines.append(
            f"- **LO (authors preset): speed against monotone J1*.** {cases}. {monotone} The plain LO problem (18) "
            f"has no terminal ingredients, so "
            f"Theorem 3's monotonicity is not promised for it: the error-dynamics formulation (30) with "
            f"Theorem 3's ε rule is the one that claims it.")
    return lines


def _by_backend(claims: pd.DataFrame) -> list[str]:
    """Claims × backends: the measured value and the verdict of every backend that ran them."""
    solvers = list(dict.fromkeys(claims["solver"]))
    if len(solvers) < 2:
        return []
    cell = claims.assign(v=claims["measured"].astype(str) + " (" + claims["holds"].str.replace("**", "") + ")")
    wide = cell.pivot_table(index=["claim", "conventions"], columns="solver", values="v", aggfunc="first", sort=False)
    wide = wide[solvers].reset_index()
    counts = ", ".join(f"{s}: {int((claims[claims['solver'] == s]['holds'] == 'holds').sum())} of "
                       f"{int((claims['solver'] == s).sum())}" for s in solvers)
    return ["## Claims by backend", "", f"Claims that hold: {counts}.", "", _markdown_table(wide), ""]


def write_reproduction_report(out: str | Path) -> Path:
    out = Path(out)
    claims = pd.read_csv(out / "claims.csv")
    experiments = pd.read_csv(out / "experiments.csv", dtype=str, keep_default_na=False)
    summaries = []
    for run_json in sorted((out / "runs").glob("*/run.json")):
        meta = json.loads(run_json.read_text())
        s = json.loads((run_json.parent / "summary.json").read_text())
        summaries.append({
            "run": meta["label"], "solver": meta["solver"], "steps": s["steps"], "failed": s["failed_steps"],
            "final path error [m]": f"{s['final_path_error']:.2e}",
            "mean surge last 5 s [m/s]": f"{s['mean_surge_last_5s']:.3f}",
            "median solve [ms]": f"{1e3 * s['median_solve_time_s']:.2f}",
            "p95 solve [ms]": f"{1e3 * s['p95_solve_time_s']:.2f}",
            "max solve [ms]": f"{1e3 * s['max_solve_time_s']:.2f}",
        })
    figures = _figures(out)
    if "solver" not in claims.columns:
        claims.insert(0, "solver", "ipopt")
    claims = claims.assign(holds=claims["holds"].map({True: "holds", False: "**does not hold**"}))
    primary = claims["solver"].iloc[0]
    main = claims[claims["solver"] == primary]
    held = (main["holds"] == "holds").sum()
    text = [
        "# Reproduction of Section VI",
        "",
        f"{held} of {len(main)} claim checks hold with {primary}. Each claim is measured under the paper's text "
        "conventions (`paper`) and the authors' published code conventions (`authors`); the criteria state every "
        "threshold.",
        "",
        "## Claims",
        "",
        _markdown_table(main.drop(columns="solver")),
        "",
        *_by_backend(claims),
        "## What explains the mismatches",
        "",
        *_findings(experiments),
        "",
        _markdown_table(experiments),
        "",
        "## Runs",
        "",
        _markdown_table(pd.DataFrame(summaries)),
        "",
        "## Figures",
        "",
        *[f"![{title}]({path})\n" for title, path in figures],
    ]
    report = out / "REPRODUCTION.md"
    report.write_text("\n".join(text))
    return report
