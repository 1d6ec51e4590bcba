"""The ``mompc`` command: solve, simulate, theorem1, reproduce, compare, report.

Bad input ends with one line ``error: <field>: <what is wrong>`` on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import NoReturn, Sequence

import numpy as np

from bench.serialize import dumps
from bench.study.command import prepare_out
from problems.errors import ScenarioError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, no usage dump
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _setup(args: argparse.Namespace):
    """(scenario, problem, configuration, solver) of a scenario file or built-in name and a --solver label."""
    from problems.build import build_problem
    from problems.scenario import load_scenario
    from solvers import configuration

    scenario = load_scenario(args.scenario)
    config = configuration(args.solver)
    solver = config.make(scenario.solver_options)
    return scenario, build_problem(scenario), config, solver


def cmd_solve(args: argparse.Namespace) -> int:
    from bench.controller import MOMPCController

    scenario, problem, _, solver = _setup(args)
    xi = problem.initial_xi()
    d = MOMPCController(problem, solver).decide(xi, 0.0, xi[6])
    s_r, sdot_r = d.P[:, 0], d.P[:, 1]
    r = d.result  # the last stage's iterate, also when it failed
    out = {
        "status": d.status, "success": d.success, "solver": args.solver,
        "formulation": scenario.formulation, "conventions": scenario.conventions_name,
        "J1": r.J[0], "J2": r.J[1], "objective": r.objective,
        "alpha": d.alpha, "nu": d.nu, "J1_star": d.J1_star, "delta": d.delta,
        "U": r.U, "X": problem.plant_trajectory(r.Z),
        "s_r": s_r, "sdot_r": sdot_r, "iterations": d.iterations, "solve_time_s": d.solve_time_s,
        "stages": d.stages,
    }
    if args.json:
        print(dumps(out))
    else:
        print(f"{args.solver} {scenario.formulation} ({scenario.conventions_name}): {d.status}, "
              f"{d.iterations} iterations, {1e3 * d.solve_time_s:.2f} ms")
        print(f"  J1 = {r.J[0]:.6g}, J2 = {r.J[1]:.6g}, objective = {r.objective:.6g}")
        print(f"  omega_0 = {np.array2string(r.U[0], precision=4)}")
        if d.alpha is not None:
            print(f"  alpha = {d.alpha:.6g}")
        if d.nu is not None:
            print(f"  nu = {d.nu:.6g}, J1* = {d.J1_star:.6g}, delta = {d.delta:.6g}")
    return 0 if d.success else 1


def _all() -> list[str]:
    """What ``--solver all`` means: the default comparison's converged configurations."""
    from solvers import configurations

    return [c.label for c in configurations() if not c.closed_loop_only]


def cmd_simulate(args: argparse.Namespace) -> int:
    from bench.closed_loop import run_closed_loop, stderr_progress, write_run
    from reports.read import MANIFEST_FILE, RUN_FILES

    scenario, problem, config, solver = _setup(args)
    out = prepare_out(args.out, (*RUN_FILES, MANIFEST_FILE))
    print(f"simulating {scenario.name}: {scenario.formulation}, {scenario.conventions_name} conventions, "
          f"{scenario.steps} steps with {args.solver}", file=sys.stderr)
    log = run_closed_loop(problem, solver, progress=stderr_progress(scenario.name))
    summary = write_run(log, out, config.record(scenario.solver_options))
    print(dumps(summary, indent=2))
    counts = ", ".join(f"{n} {word}" for word, n in sorted(log.status_counts().items()))
    print(f"{config.label}: run {log.status}, {summary['steps']} steps, {summary['failed_steps']} failed "
          f"(statuses: {counts})", file=sys.stderr)
    return 1 if args.strict and (summary["failed_steps"] or log.status != "completed") else 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from bench.reproduce import PAPER_DT, reproduce
    from problems.scenario import MAX_STEPS
    from problems.validate import number
    from solvers import configuration, reference

    names = _all() if args.solver == "all" else list(dict.fromkeys(n.strip() for n in args.solver.split(",")))
    for name in names:
        configuration(name).make()  # an unknown or unavailable name fails before any work
    ref = reference().label
    if names[0] != ref and ref in names:
        names = [ref] + [n for n in names if n != ref]  # the reference runs the experiments
    duration = number("--duration", args.duration, positive=True)
    if duration / PAPER_DT > MAX_STEPS:
        raise ScenarioError("--duration", f"gives {duration / PAPER_DT:.3g} steps; at most {MAX_STEPS}")
    reproduce(prepare_out(args.out, ("claims.csv",)), solver_names=tuple(names), duration=duration)
    return 0


def _names(field: str, value: str | None, known: Sequence[str]) -> list[str] | None:
    """A comma-separated list of names, each one of ``known``."""
    if value is None:
        return None
    names = [v.strip() for v in value.split(",") if v.strip()]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise ScenarioError(field, f"unknown name(s) {', '.join(unknown) or repr(value)} (known: {', '.join(known)})")
    return names


def cmd_theorem1(args: argparse.Namespace) -> int:
    """Theorem 1 at the scenario's initial state, for one backend or several (then with the ν spread)."""
    from bench.theorem1 import cross_backend, format_case, format_spread
    from problems.build import build_problem
    from problems.scenario import load_scenario
    from problems.validate import number
    from solvers import available_labels, configurations, labels

    scenario = load_scenario(args.scenario)
    names = _all() if args.solver == "all" else _names("--solver", args.solver, labels())
    if names and set(names) - set(available_labels()):
        raise ScenarioError("--solver", f"not available here: {', '.join(sorted(set(names) - set(available_labels())))}")
    epsilons = None if not args.epsilon else [number("--epsilon", e, nonneg=True) for e in args.epsilon]
    options = {n: scenario.solver_options for n in names}
    cases, spread = cross_backend(build_problem(scenario), configurations(names), epsilons, options)
    if args.json:
        for case in cases:
            print(dumps(case))
    else:
        for case in cases:
            print(format_case(case))
        if len(names) > 1:
            print("nu across backends:")
            print(format_spread(spread))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    """The study of the paper's scenarios (bench/compare.py), its report, and the comparison report."""
    from bench.compare import DEFAULT_SCENARIOS, HORIZONS, REPEATS, compare, default_configs
    from bench.study.command import finish, workers_arg
    from problems.scenario import builtin_names
    from problems.validate import integer
    from solvers import available_labels, configurations

    solvers = _names("--solvers", args.solvers, available_labels())
    scenarios = _names("--scenarios", args.scenarios, builtin_names())
    steps = None if args.steps is None else integer("--steps", args.steps, 1, 100_000)
    repeats = REPEATS if args.repeats is None else integer("--repeats", args.repeats, 1, 100)
    workers = 1 if args.workers is None else workers_arg(args.workers)
    out = prepare_out(args.out)
    configs = configurations(solvers) if solvers else default_configs()
    print(f"comparing {len(configs)} configurations ({', '.join(c.label for c in configs)}) "
          f"on {', '.join(scenarios or DEFAULT_SCENARIOS)}, {repeats} repeats", file=sys.stderr)
    outcome = compare(out, tuple(scenarios or DEFAULT_SCENARIOS), configs, () if args.no_scaling else HORIZONS,
                      steps, repeats=repeats, workers=workers, dask=args.dask, fresh=args.fresh,
                      show_progress=not args.no_progress)
    from reports.comparison import load_results, write_report
    from reports.study import write_study_report

    try:
        results = load_results([outcome.results])
    except ValueError as exc:
        raise ScenarioError("RESULTS", str(exc)) from None
    comparison = write_report(results, prepare_out(str(out / "comparison")))
    summary = write_study_report(out / "study", out, links={
        "The comparison report: single solves against the reference, horizon scaling, Theorem 1, Pareto front":
            "comparison/index.html"})
    print(f"report: {out / 'index.html'} and {out / 'README.md'}; {out / 'comparison' / 'index.html'}",
          file=sys.stderr)
    print(dumps({**summary, "comparison": comparison}, indent=2))
    return finish(outcome.study, args.strict)


def _report(paths: Sequence[str | Path], out_value: str) -> int:
    from reports.comparison import load_results, write_report

    try:
        results = load_results(paths)
    except ValueError as exc:
        raise ScenarioError("RESULTS", str(exc)) from None
    out = prepare_out(out_value, ("index.html", "README.md"))
    try:
        summary = write_report(results, out)
    except ValueError as exc:  # a result file that names an output outside --out, or malformed past loading
        raise ScenarioError("RESULTS", str(exc)) from None
    print(f"report: {out / 'index.html'} and {out / 'README.md'}", file=sys.stderr)
    print(dumps(summary, indent=2))
    return 0


def cmd_backends(args: argparse.Namespace) -> int:
    """The backend records: what each one is, whether it runs here, and its configurations."""
    from solvers import backends, configurations_of

    rows = []
    for b in backends().values():
        configs = configurations_of(b)
        rows.append({**configs[0].record(), "available": b.availability() or "yes", "default": b.default,
                     "not_default": b.not_default, "configurations": [c.label for c in configs],
                     "reference": b.reference_options is not None})
    if args.json:
        print(dumps(rows, indent=2))
        return 0
    for r in rows:
        flags = ", ".join(f for f, on in (("reference", r["reference"]), ("default", r["default"])) if on)
        print(f"{r['name']:<20} {r['method']}")
        print(f"{'':<20} available: {r['available']}; agreement {r['agreement_tol']:g}; {flags or 'not default'}"
              + (f" ({r['not_default']})" if r["not_default"] else "")
              + (f"; approximate: {r['approximate']}" if r["approximate"] else "")
              + (f"; configurations: {', '.join(r['configurations'])}" if len(r["configurations"]) > 1 else ""))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from reports.study import is_study, write_study_report

    if len(args.results) == 1 and is_study(args.results[0]):  # a study's store (mompc study, or compare's DIR/study)
        out = prepare_out(args.out, ("index.html", "README.md"))
        try:
            summary = write_study_report(args.results[0], out)
        except ValueError as exc:
            raise ScenarioError("RESULTS", str(exc)) from None
        print(f"report: {out / 'index.html'} and {out / 'README.md'}", file=sys.stderr)
        print(dumps(summary, indent=2))
        return 0
    return _report(args.results, args.out)


def cmd_study(args: argparse.Namespace) -> int:
    """A solver-selection study (bench/study/command.py): a test set or spec, resumable, then its report."""
    from bench.study.command import cmd_study as study

    return study(args)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mompc", description="Multi-objective MPC path following of an AUV: solver benchmark.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, fn, help_ in (("solve", cmd_solve, "one MOMPC solve at the scenario's initial state"),
                            ("simulate", cmd_simulate, "a closed-loop run (Algorithm 1 or 2)")):
        p = sub.add_parser(name, help=help_)
        p.add_argument("scenario", help="scenario file (TOML) or built-in scenario name (e.g. paper-ws)")
        p.add_argument("--solver", help="a backend or configuration label, e.g. sqp-piqp-rti (default: the reference)")
        if name == "solve":
            p.add_argument("--json", action="store_true", help="print one JSON object")
        else:
            p.add_argument("--out", required=True, help="output directory")
            p.add_argument("--strict", action="store_true", help="exit 1 if any step failed or the run diverged")
        p.set_defaults(fn=fn)
    p = sub.add_parser("theorem1", help="Theorem 1 (WS/LO dual-weight equivalence) at the initial state")
    p.add_argument("scenario", help="scenario file (TOML) or built-in scenario name")
    p.add_argument("--solver", help="a backend, a comma-separated list, or 'all' (default: the reference)")
    p.add_argument("--epsilon", type=float, action="append",
                   help="ε of LO stage 2 (repeatable; default: 0 and one ε of each case of the proof)")
    p.add_argument("--json", action="store_true", help="one JSON object per case")
    p.set_defaults(fn=cmd_theorem1)
    p = sub.add_parser("reproduce", help="Section VI of the paper under both convention presets")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--solver",
                   help="a backend, a comma-separated list, or all (the default comparison's backends; claims per backend, the first runs the experiments)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run (default 20)")
    p.set_defaults(fn=cmd_reproduce)
    p = sub.add_parser("compare", help="every available backend on the paper's scenarios, then the report")
    p.add_argument("--out", required=True, help="output directory (results/ and the report)")
    p.add_argument("--solvers", help="comma-separated configuration labels (default: every available default one, "
                                     "and the slow ones for their compare_steps)")
    p.add_argument("--scenarios", help="comma-separated built-in scenario names (default: paper-ws,paper-lo)")
    p.add_argument("--steps", type=int, help="closed-loop steps per run (default: the scenario's duration)")
    p.add_argument("--no-scaling", action="store_true", help="skip the horizon-scaling study")
    from bench.study.command import add_compare_arguments

    add_compare_arguments(p)
    p.set_defaults(fn=cmd_compare)
    p = sub.add_parser("backends", help="the backend records: method, availability, tolerance, configurations")
    p.add_argument("--json", action="store_true", help="one JSON list of the records")
    p.set_defaults(fn=cmd_backends)
    from bench.study.command import add_parser as add_study_parser

    add_study_parser(sub, cmd_study)
    p = sub.add_parser("report", help="the comparison report from result files")
    p.add_argument("results", nargs="+", help="result files or directories (searched recursively)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(fn=cmd_report)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if getattr(args, "solver", "") is None:
            from solvers import reference

            args.solver = reference().label
        return args.fn(args)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of stdout went away (e.g. `| head`): nothing left to say
        return 0
    except OSError as exc:  # an output file that could not be written after all
        print(f"error: --out: cannot write {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
