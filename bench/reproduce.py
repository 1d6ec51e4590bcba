"""``mompc reproduce``: Section VI under both convention presets, with the claims measured.

Runs (each written to ``OUT/runs/<label>/`` as soon as it finishes):
- WS-MOMPC (Section VI-A weights) for β ∈ BETAS under each preset;
- LO-MOMPC (Section VI-B weights) under each preset, ε relative to J1* at its default;
- the claims again under the switches that matter (VARIANTS): the authors preset with
  ``feedforward = "full"`` (every term of (37) in ω_ref instead of the code's reduced form),
  and LO as Section V's problem: the authors' LO (``authors-lo-section5``: error
  coordinates, terminal equality, Theorem 3's ε with the code's Q_ε, clamp and offset) and
  the text's (``paper-lo-terminal``);
- experiments that explain the claims that do not hold with the printed parameters:
  the paper preset with the feed-forward input reference (the one switch that sets the
  surge), and LO for larger ε (the trade-off between monotone J1* and the speed assignment).
Then the claims table (``claims.csv``: one row per claim and variant, the column
``variant`` naming the preset and the switches changed), the experiments table
(``experiments.csv``), the Pareto front of Remark 2 (``pareto.csv``), the figures and
``REPRODUCTION.md`` (see reports/reproduction.py).

With several solvers, the first runs everything above; each other one runs the claims'
runs of the two presets (WS for every β, LO at the default ε) into
``OUT/backends/<solver>/<label>/``, and its claims join ``claims.csv`` under its name.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path as FsPath

from bench.claims import lo_claims, ws_claims
from bench.closed_loop import ClosedLoopLog, run_closed_loop, stderr_progress, write_run
from bench.metrics import monotonicity
from bench.pareto import pareto_study, write_pareto_csv
from bench.serialize import write_csv
from problems.build import build_problem
from problems.scenario import DEFAULT_EPSILON_REL, Scenario, load_builtin
from solvers import configuration, reference

# β of Fig. 1 is not printed (docs/paper.md, item 5): a decade either side of Fig. 2's β = 1.
BETAS = (0.1, 1.0, 10.0)
LO_EPSILON_REL = (DEFAULT_EPSILON_REL, 0.1, 1.0)
LO_EPSILON_ABS = 100.0  # an absolute ε: unlike a relative one it does not vanish with J1*
PRESETS = ("paper", "authors")
PAPER_DT = 0.1  # Δt of Section VI
# The claims under single switches of a preset: (label, preset, switches changed). The label names
# the claims' variant and prefixes the runs (``ws-<label>-beta<β>``, ``lo-<label>``).
WS_VARIANTS = (("authors-ff-full", "authors", {"feedforward": "full"}),)
LO_VARIANTS = (("authors-ff-full", "authors", {"feedforward": "full"}),)
# LO as Section V's problem (built-in scenarios): (label, preset, scenario).
LO_SECTION5 = (("authors-section5", "authors", "authors-lo-section5"), ("paper-section5", "paper", "paper-lo-terminal"))


def variant_name(preset: str, switches: dict[str, str] | None = None, scenario: str | None = None) -> str:
    """The claims' variant: the preset, then the switches changed or the Section V scenario run."""
    parts = [f"{k} = {v}" for k, v in (switches or {}).items()]
    if scenario is not None:
        parts.append(f"Section V LO ({scenario})")
    return preset if not parts else f"{preset}, " + ", ".join(parts)


def with_switches(scenario: Scenario, switches: dict[str, str]) -> Scenario:
    return scenario.with_(conventions=replace(scenario.conventions, **switches))


def paper_scenario(formulation: str, conventions: str, duration: float) -> Scenario:
    """Section VI under a preset: the built-in scenario ``<conventions>-<formulation>`` (scenario files)."""
    return load_builtin(f"{conventions}-{formulation}").with_(duration=duration)


def reproduce(out: str | FsPath, solver_names: tuple[str, ...] | None = None, duration: float = 20.0) -> FsPath:
    out = FsPath(out)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    claims, experiments = [], []
    solver_names = solver_names or (reference().label,)
    solver_name = solver_names[0]

    def run(label: str, scenario: Scenario, name: str = solver_name, into: FsPath = runs_dir) -> ClosedLoopLog:
        print(f"[{time.perf_counter() - started:5.1f} s] {label} ({name})", file=sys.stderr, flush=True)
        config = configuration(name)
        log = run_closed_loop(build_problem(scenario), config.make(scenario.solver_options),
                              progress=stderr_progress(label, every=100))
        write_run(log, into / label, config.record(scenario.solver_options), label=label)
        return log

    def claim_rows(found: list, name: str, variant: str | None = None) -> list[dict]:
        return [{"solver": name, **replace(c, variant=variant).row()} for c in found]

    def experiment(label: str, log: ClosedLoopLog, purpose: str, variant: str | None = None) -> None:
        n_inc = monotonicity(log.column("J1_star")[:-1]).violations
        m = log.metrics()
        t_conv = m["convergence_time_s"]
        sc = log.problem.scenario
        experiments.append({
            "run": label, "purpose": purpose, "formulation": sc.formulation, "conventions": sc.conventions_name,
            "variant": variant or sc.conventions_name,
            "input_reference": sc.conventions.input_reference, "feedforward": sc.conventions.feedforward,
            "coordinates": sc.coordinates,
            "epsilon": _epsilon_label(sc),
            "convergence_time_s": "" if t_conv is None else t_conv,
            "mean_surge_last_5s": round(m["mean_surge_last_5s"], 4),
            "J1_star_increases": n_inc if sc.formulation == "lo" else "",
            "failed_steps": sum(not r["success"] for r in log.rows[:-1]),
        })

    for conv in PRESETS:
        ws = paper_scenario("ws", conv, duration)
        logs = {b: run(f"ws-{conv}-beta{b:g}", ws.with_(beta=b)) for b in BETAS}
        claims += claim_rows(ws_claims(logs, conv), solver_name)
        lo = paper_scenario("lo", conv, duration)
        lo_log = run(f"lo-{conv}", lo)
        claims += claim_rows(lo_claims(lo_log, conv), solver_name)
        experiment(f"ws-{conv}-beta1", logs[1.0], "WS as printed")
        experiment(f"lo-{conv}", lo_log, "LO as printed (default ε)")
        for eps in LO_EPSILON_REL[1:]:
            label = f"lo-{conv}-epsrel{eps:g}"
            experiment(label, run(label, lo.with_(epsilon_rel=eps)), "LO with a larger relative ε")
        label = f"lo-{conv}-eps{LO_EPSILON_ABS:g}"
        experiment(label, run(label, lo.with_(epsilon=LO_EPSILON_ABS)), "LO with an absolute ε")
        _write_csv(out / "claims.csv", claims)
        _write_csv(out / "experiments.csv", experiments)

    # The claims under the switches that matter (WS_VARIANTS, LO_VARIANTS, LO_SECTION5).
    for label, conv, switches in WS_VARIANTS:
        ws = with_switches(paper_scenario("ws", conv, duration), switches)
        logs = {b: run(f"ws-{label}-beta{b:g}", ws.with_(beta=b)) for b in BETAS}
        claims += claim_rows(ws_claims(logs, conv), solver_name, variant_name(conv, switches))
        experiment(f"ws-{label}-beta1", logs[1.0], f"WS, {conv} preset with " + _switch_text(switches),
                   variant_name(conv, switches))
    for label, conv, switches in LO_VARIANTS:
        lo_log = run(f"lo-{label}", with_switches(paper_scenario("lo", conv, duration), switches))
        claims += claim_rows(lo_claims(lo_log, conv), solver_name, variant_name(conv, switches))
        experiment(f"lo-{label}", lo_log, f"LO, {conv} preset with " + _switch_text(switches),
                   variant_name(conv, switches))
    for label, conv, name in LO_SECTION5:
        lo_log = run(f"lo-{label}", load_builtin(name).with_(duration=duration))
        claims += claim_rows(lo_claims(lo_log, conv), solver_name, variant_name(conv, scenario=name))
        experiment(f"lo-{label}", lo_log, f"LO as Section V's problem, built-in {name}", variant_name(conv, scenario=name))
    _write_csv(out / "claims.csv", claims)

    ws = paper_scenario("ws", "paper", duration)
    label = "ws-paper-beta1-feedforward"
    sc = ws.with_(conventions=replace(ws.conventions, input_reference="feedforward"))
    experiment(label, run(label, sc), "paper preset, input penalty on ω − ω_ref",
               variant_name("paper", {"input_reference": "feedforward"}))
    _write_csv(out / "experiments.csv", experiments)

    for name in solver_names[1:]:
        into = out / "backends" / name
        for conv in PRESETS:
            ws = paper_scenario("ws", conv, duration)
            logs = {b: run(f"ws-{conv}-beta{b:g}", ws.with_(beta=b), name, into) for b in BETAS}
            claims += claim_rows(ws_claims(logs, conv), name)
            claims += claim_rows(lo_claims(run(f"lo-{conv}", paper_scenario("lo", conv, duration), name, into), conv), name)
            _write_csv(out / "claims.csv", claims)

    # Remark 2: the LO ε-sweep and the WS α-sweep on one Pareto front (paper preset, initial state).
    print(f"[{time.perf_counter() - started:5.1f} s] Pareto front", file=sys.stderr, flush=True)
    rows, _ = pareto_study(build_problem(paper_scenario("ws", "paper", duration)), configuration(solver_name).make())
    write_pareto_csv(rows, out / "pareto.csv")

    from reports.reproduction import write_reproduction_report

    report = write_reproduction_report(out)
    print(f"[{time.perf_counter() - started:5.1f} s] wrote {report}", file=sys.stderr, flush=True)
    return report


def _switch_text(switches: dict[str, str]) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in switches.items())


def _epsilon_label(sc: Scenario) -> str:
    if sc.formulation != "lo":
        return ""
    if sc.coordinates == "error" and sc.epsilon_rule == "theorem3":
        clamp = "" if sc.epsilon_max is None else f", ≤ {sc.epsilon_max:g}"
        offset = "" if not sc.epsilon_offset else f", + {sc.epsilon_offset:g}"
        return f"Theorem 3{clamp}{offset}"
    if sc.epsilon is not None:
        return f"{sc.epsilon:g}"
    return f"{DEFAULT_EPSILON_REL if sc.epsilon_rel is None else sc.epsilon_rel:g} J1*"


def _write_csv(path: FsPath, rows: list[dict]) -> None:
    write_csv(path, list(rows[0]), rows)
