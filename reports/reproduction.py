"""REPRODUCTION.md and the Section VI figures, from the files ``mompc reproduce`` wrote.

Reads only result files: ``claims.csv``, ``experiments.csv`` and ``runs/<label>/``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from reports.figures import load_run, plot_inputs, plot_paths, plot_solve_times, plot_surge, plot_value_functions

BETA_LABELS = ("beta0.1", "beta1", "beta10")


def _markdown_table(df: pd.DataFrame) -> str:
    cells = df.map(lambda v: "" if pd.isna(v) else str(v))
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
    return made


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
    claims = claims.assign(holds=claims["holds"].map({True: "holds", False: "**does not hold**"}))
    held = (claims["holds"] == "holds").sum()
    text = [
        "# Reproduction of Section VI",
        "",
        f"{held} of {len(claims)} claim checks hold. Each claim is measured under the paper's text conventions "
        "(`paper`) and the authors' published code conventions (`authors`); the criteria state every threshold.",
        "",
        "## Claims",
        "",
        _markdown_table(claims),
        "",
        "## Experiments that explain the mismatches",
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
