"""REPRODUCTION.md and the Section VI figures, from the files ``mompc reproduce`` wrote.

Reads only result files (through :mod:`reports.read`): ``claims.csv``, ``experiments.csv``,
``pareto.csv`` and ``runs/<label>/``. Every number in the prose is computed from them: the
thrust that holds the surge reference comes from the run's ``vehicle`` and ``u_ref`` in
run.json (:func:`holding_thrust`), the ε of each experiment from experiments.csv, the first
closed-loop step from row 0 of the runs' trajectory.csv. The one exception is
:data:`AUTHORS_CODE_FIRST_STEP`, a number measured outside the project with the authors' own
code, quoted as such.

The claims table (:func:`claims_by_variant`) has one row per claim and one column per
``variant`` of claims.csv (the preset, or the preset with the switches changed), in the order
of :data:`VARIANT_ORDER`, variants it does not know after those; a file without a ``variant``
column takes ``conventions`` for it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import pandas as pd

from reports.figures import load_run, plot_inputs, plot_paths, plot_solve_times, plot_surge, plot_value_functions
from reports.outpaths import OutDir, write_text
from reports.pareto import plot_pareto
from reports.read import CLAIMS, EXPERIMENTS, RUN, SUMMARY, TRAJECTORY, read_json, read_table
from reports.render import markdown_table, plain

BETA_LABELS = ("beta0.1", "beta1", "beta10")
PRESETS = ("paper", "authors")
# The claims' variants in the column order of the claims table (bench/reproduce.py, variant_name).
VARIANT_ORDER = ("paper", "authors", "authors, feedforward = full", "authors, Section V LO (authors-lo-section5)",
                 "paper, Section V LO (paper-lo-terminal)")
# Figs. 4-7 are drawn for these LO runs too, next to the preset's, when the run exists.
EXTRA_LO_FIGURES = (("authors", "lo-authors-section5"),)
# The first WS step (β = 1) under the authors preset, as the reduced and the full feed-forward.
FIRST_STEP_RUNS = ("ws-authors-beta1", "ws-authors-ff-full-beta1")
# External: the first closed-loop step of the authors' own (MATLAB) code on the same scenario, measured
# outside the project (docs/paper.md, "The text against the authors' published code"). Not from any result file.
AUTHORS_CODE_FIRST_STEP = {"vs": 1.529, "Fr": -489.6}


def holding_thrust(vehicle: Mapping[str, Any], u: float) -> float:
    """The surge thrust that holds the surge speed ``u`` in steady state: X_u u + D_u u |u| [N]."""
    return float(vehicle["X_u"]) * u + float(vehicle["D_u"]) * u * abs(u)


def _lo_specs(lo: Any, suffix: str, tail: str) -> list[tuple[str, Any, Any, str]]:
    """Figs. 4-7 of one LO run: (file name, plot function, run, title); ``tail`` ends each title."""
    return [
        (f"fig4_lo_path_{suffix}.png", plot_paths, lo, f"Fig. 4: LO-MOMPC path {tail}"),
        (f"fig5_lo_surge_{suffix}.png", plot_surge, lo, f"Fig. 5: LO-MOMPC surge {tail}"),
        (f"fig6_lo_inputs_{suffix}.png", plot_inputs, lo, f"Fig. 6: LO-MOMPC inputs {tail}"),
        (f"fig7_lo_values_{suffix}.png", plot_value_functions, lo, f"Fig. 7: LO-MOMPC optimal values {tail}"),
    ]


def _figures(out: OutDir, variants: Mapping[str, str]) -> list[tuple[str, str]]:
    """Draw the figures; ``variants``: the variant of each run (experiments.csv), for the extra LO runs' titles."""
    made = []
    for conv in PRESETS:
        ws = [load_run(out.path("runs", f"ws-{conv}-{b}")) for b in BETA_LABELS]
        lo = load_run(out.path("runs", f"lo-{conv}"))
        specs = [
            (f"fig1_ws_paths_{conv}.png", plot_paths, ws, f"Fig. 1: WS-MOMPC paths ({conv} conventions)"),
            (f"fig2_ws_surge_{conv}.png", plot_surge, ws[1], f"Fig. 2: WS-MOMPC surge, β = 1 ({conv})"),
            (f"fig3_ws_inputs_{conv}.png", plot_inputs, ws[1], f"Fig. 3: WS-MOMPC inputs, β = 1 ({conv})"),
            *_lo_specs(lo, conv, f"({conv})"),
        ]
        for preset, label in EXTRA_LO_FIGURES:
            if preset == conv and out.path("runs", label, "run.json").is_file():
                tail = f"— {variants[label]}, run {label}" if variants.get(label) else f"— run {label}"
                specs += _lo_specs(load_run(out.path("runs", label)), out.slug(label), tail)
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
    if "variant" in e.columns:  # the preset's own LO runs; the variants have their own line
        authors_lo = [r for r in authors_lo if _variant_of(e, r) == "authors"]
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
    lines += _variant_findings(e, surge, incs, eps)
    return lines


def _variant_of(e: pd.DataFrame, run: str) -> str:
    v = e.loc[run, "variant"] if "variant" in e.columns else None
    return str(e.loc[run, "conventions"]) if v is None or pd.isna(v) else str(v)


def _variant_findings(e: pd.DataFrame, surge: Any, incs: Any, eps: Any) -> list[str]:
    """Each run of a variant (not a plain preset) against its preset's run of the same formulation."""
    if "variant" not in e.columns or "conventions" not in e.columns or "formulation" not in e.columns:
        return []
    variants = {r: _variant_of(e, r) for r in e.index}

    def numbers(run: str) -> str:
        lo = str(e.loc[run, "formulation"]) == "lo"
        return f"surge {surge(run)}" + (f", J1* up in {incs(run)} steps, ε = {eps(run)}" if lo else "")

    items = []
    for run, variant in variants.items():
        preset, form = str(e.loc[run, "conventions"]), str(e.loc[run, "formulation"])
        if variant == preset:
            continue
        base = next((r for r, v in variants.items() if v == preset and str(e.loc[r, "formulation"]) == form), None)
        against = f" (`{base}`: {numbers(base)})" if base is not None else ""
        items.append(f"  - `{variant}`, `{run}`: {numbers(run)}{against}.")
    if not items:
        return []
    return ["- **The variants against their preset** (surge: the mean over the last 5 s; each against the preset's "
            "run of the same formulation).", *items]


def variant_order(variants: Any) -> list[str]:
    """The distinct ``variants`` as the claims table's columns: VARIANT_ORDER first, the others as they come."""
    seen = list(dict.fromkeys(str(v) for v in variants))
    return [v for v in VARIANT_ORDER if v in seen] + [v for v in seen if v not in VARIANT_ORDER]


def _cells(claims: pd.DataFrame) -> pd.Series:
    """``measured (holds)`` or ``measured (**does not hold**)`` (``holds`` already in words)."""
    return claims["measured"].fillna("").astype(str) + " (" + claims["holds"].astype(str) + ")"


def claims_by_variant(claims: pd.DataFrame) -> pd.DataFrame:
    """One backend's claims (``holds`` in words, a ``variant`` column) as claim × variant, then the criterion.

    A cell is ``measured (verdict)``; a claim a variant did not measure (WS under a Section V LO) is empty.
    The claims keep their order in the file; a claim measured under different criteria lists each once.
    """
    order = variant_order(claims["variant"])
    claim_order = list(dict.fromkeys(claims["claim"].astype(str)))
    cells = claims.assign(cell=_cells(claims), claim=claims["claim"].astype(str),
                          variant=claims["variant"].astype(str))
    wide = cells.pivot_table(index="claim", columns="variant", values="cell", aggfunc="first", sort=False)
    wide = wide.reindex(index=claim_order, columns=order)
    criteria = cells.groupby("claim", sort=False)["criterion"].agg(
        lambda c: " / ".join(dict.fromkeys(str(x) for x in c if not pd.isna(x))))
    wide["criterion"] = criteria.reindex(claim_order)
    wide = wide.reset_index()
    wide.columns.name = None
    return wide


def _headline(main: pd.DataFrame, solver: str) -> list[str]:
    """"N of M claim checks hold with <solver>", over all variants and per variant."""
    held = int((main["holds"] == "holds").sum())
    lines = [f"{held} of {len(main)} claim checks hold with {solver}, over all variants:", ""]
    for v in variant_order(main["variant"]):
        part = main[main["variant"].astype(str) == v]
        lines.append(f"- `{v}`: {int((part['holds'] == 'holds').sum())} of {len(part)} claim checks hold "
                     f"with {solver}")
    return lines


def _by_backend(claims: pd.DataFrame) -> list[str]:
    """Claims × backends: the measured value and the verdict of every backend, on the variants all of them ran."""
    solvers = list(dict.fromkeys(claims["solver"]))
    if len(solvers) < 2:
        return []
    ran = [set(claims.loc[claims["solver"] == s, "variant"].astype(str)) for s in solvers]
    common = [v for v in variant_order(claims["variant"]) if all(v in r for r in ran)]
    shared = claims[claims["variant"].astype(str).isin(common)]
    verdict = shared["holds"].str.replace("**", "", regex=False)
    cell = shared.assign(v=shared["measured"].fillna("").astype(str) + " (" + verdict + ")")
    wide = cell.pivot_table(index=["claim", "variant"], columns="solver", values="v", aggfunc="first", sort=False)
    wide = wide[solvers].reset_index()
    wide.columns.name = None
    counts = ", ".join(f"{s}: {int((shared[shared['solver'] == s]['holds'] == 'holds').sum())} of "
                       f"{int((shared['solver'] == s).sum())}" for s in solvers)
    only = [v for v in variant_order(claims["variant"]) if v not in common]
    rest = (f" The variants {', '.join(f'`{v}`' for v in only)} ran with {solvers[0]} only (the claims table above)."
            if only else "")
    scope = f"On the variants every backend ran ({', '.join(f'`{v}`' for v in common)})."
    return ["## Claims by backend", "", f"Claims that hold: {counts}. {scope}{rest}", "",
            markdown_table(plain(wide)), ""]


def first_step(out: OutDir, metas: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The first closed-loop step (row 0 of trajectory.csv: v_s, F_r) of FIRST_STEP_RUNS, against the authors' code."""
    parts = []
    for label in FIRST_STEP_RUNS:
        file = out.path("runs", label, "trajectory.csv")
        if not file.is_file():
            continue
        row = read_table(file, TRAJECTORY).iloc[0]
        ff = (metas.get(label, {}).get("switches") or {}).get("feedforward")
        name = f"`{label}`" + (f" (feedforward = {ff})" if ff else "")
        parts.append(f"{name}: v_s = {_signed(row['vs'], '.3f')}, F_r = {_signed(row['Fr'], '.1f')} N·m")
    if not parts:
        return []
    ext = AUTHORS_CODE_FIRST_STEP
    return ["## First step against the authors' code", "",
            f"First closed-loop step (t = 0, row 0 of trajectory.csv): {'; '.join(parts)}. The authors' own code "
            f"gives v_s = {_signed(ext['vs'], '.3f')}, F_r = {_signed(ext['Fr'], '.1f')} N·m (external: measured "
            "outside the project with the authors' published code, quoted, not computed from these files).", ""]


def _fmt(value: Any, spec: str, scale: float = 1.0) -> str:
    return "—" if value is None or pd.isna(value) else format(scale * float(value), spec)


def _signed(value: Any, spec: str) -> str:
    """A number for prose, with a true minus sign (−)."""
    return _fmt(value, spec).replace("-", "−")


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
    if "variant" not in claims.columns:  # written before the variants: the preset is the variant
        claims.insert(list(claims.columns).index("conventions") + 1, "variant", claims["conventions"])
    variant = claims["variant"].astype(object).where(claims["variant"].notna(), claims["conventions"])
    words = claims["holds"].astype(object).map({True: "holds", False: "**does not hold**"}).fillna("—")
    return claims.assign(holds=words.astype(str), variant=variant.astype(str))


def write_reproduction_report(out: str | Path) -> Path:
    """Write ``out/REPRODUCTION.md`` and ``out/figures/*.png`` from the files under ``out``; returns the report."""
    od = OutDir(out)
    experiments = read_table(od.path("experiments.csv"), EXPERIMENTS)
    runs, metas = _run_rows(od)
    claims = _claims(od, metas)
    variants = ({str(r): str(v) for r, v in zip(experiments["run"], experiments["variant"]) if not pd.isna(v)}
                if "variant" in experiments.columns else {})
    figures = _figures(od, variants)
    primary = claims["solver"].iloc[0] if len(claims) else "—"
    main = claims[claims["solver"] == primary]
    text = [
        "# Reproduction of Section VI",
        "",
        *_headline(main, primary),
        "",
        "Each claim is measured under the paper's text conventions (`paper`), the authors' published code "
        "conventions (`authors`) and the switches that matter (the other variants: a preset and what is changed "
        "from it); the criteria state every threshold. A cell is the measured value and its verdict; a variant "
        "that does not run a claim's formulation (WS under a Section V LO) leaves it empty.",
        "",
        "## Claims",
        "",
        markdown_table(plain(claims_by_variant(main))),
        "",
        *_by_backend(claims),
        *first_step(od, metas),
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
    write_text(report, "\n".join(text))
    return report
