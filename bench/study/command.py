"""``mompc study SPEC.toml --out DIR`` (or ``--test-set NAME``): the command, its arguments, its exit status.

Exit status: 0 when every run of the study has its row (summary on stderr: runs, failed steps,
statuses per configuration), 1 with ``--strict`` when any run did not end ``ok`` or any step
failed, 2 on bad input (one line ``error: <section>.<key>: …``).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from problems.errors import ScenarioError


def prepare_out(value: str, files: tuple[str, ...] = ()) -> Path:
    """Create the output directory and check it can be written, leaving no file behind; ``files``
    (the outputs' names) must not be taken by directories: a bad --out fails before any work."""
    if not value or not value.strip():
        raise ScenarioError("--out", "must name a directory (got an empty path)")
    out = Path(value)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, prefix=".probe.")
        os.close(fd)
        os.unlink(probe)
        for name in files:
            if (out / name).is_dir():
                raise IsADirectoryError(21, "Is a directory", str(out / name))
    except FileExistsError:
        raise ScenarioError("--out", f"{value} exists and is not a directory") from None
    except OSError as exc:
        raise ScenarioError("--out", f"cannot write {exc.filename or value}: {exc.strerror}") from None
    return out


def workers_arg(value: int | None) -> int | None:
    if value is None:
        return None
    if value < 0 or value > 1024:
        raise ScenarioError("--workers", f"must be an integer in [0, 1024] (0: in this process), got {value}")
    return value


def solvers_arg(value: str | None) -> list[str] | None:
    if value is None:
        return None
    names = [v.strip() for v in value.split(",") if v.strip()]
    if not names:
        raise ScenarioError("--solvers", f"no solver named in {value!r}")
    return names


def add_parser(sub, fn) -> None:
    p = sub.add_parser("study", help="a solver-selection study: a test set or spec, resumable, then its report")
    p.add_argument("spec", nargs="?", help="study spec (TOML); or --test-set NAME")
    p.add_argument("--test-set", help="a built-in test set: smoke (under a minute) or standard (about 15 minutes)")
    p.add_argument("--out", required=True, help="study directory (the store, trajectories, scenarios, the report)")
    p.add_argument("--solvers", help="comma-separated configuration labels, replacing the spec's")
    p.add_argument("--workers", type=int, help="worker processes (default: one per core; 0: in this process)")
    p.add_argument("--dask", metavar="ADDRESS", help="run on a Dask cluster: a scheduler address, or 'local'")
    p.add_argument("--fresh", action="store_true", help="start over: forget the store's runs")
    p.add_argument("--strict", action="store_true", help="exit 1 if any run failed or any step failed")
    p.add_argument("--no-report", action="store_true", help="skip the report (mompc report DIR writes it later)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(fn=fn)


def add_compare_arguments(p) -> None:
    """The study runner's options of ``mompc compare``."""
    p.add_argument("--repeats", type=int, help="timed repetitions of every closed loop, interleaved (default 3)")
    p.add_argument("--workers", type=int, help="worker processes (default 1: one run at a time, for timing; "
                                               "0: in this process)")
    p.add_argument("--dask", metavar="ADDRESS", help="run the closed loops on a Dask cluster (an address, or 'local')")
    p.add_argument("--fresh", action="store_true", help="start over: forget the runs in DIR/study")
    p.add_argument("--strict", action="store_true", help="exit 1 if any run failed or any step failed")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def load(args: argparse.Namespace):
    from bench.study.spec import load_spec, parse_spec
    from bench.study.testsets import builtin_test_set

    if (args.spec is None) == (args.test_set is None):
        raise ScenarioError("spec", "give a spec file or --test-set NAME (one of them)")
    solvers = solvers_arg(args.solvers)
    if args.test_set is not None:
        return parse_spec(builtin_test_set(args.test_set), default_name=args.test_set, solvers=solvers)
    spec = load_spec(args.spec)
    if solvers is not None:
        spec = parse_spec(spec.source, default_name=spec.name, relative_to=Path(args.spec).parent, solvers=solvers)
    return spec


def finish(outcome, strict: bool) -> int:
    for line in outcome.summary_lines():
        print(line, file=sys.stderr)
    if not outcome.complete:
        print(f"error: {len(outcome.runs) - len(outcome.rows)} runs have no row", file=sys.stderr)
        return 1
    return 1 if strict and outcome.any_failure else 0


def cmd_study(args: argparse.Namespace) -> int:
    from bench.serialize import dumps
    from bench.study.runner import run_study

    spec = load(args)
    workers = workers_arg(args.workers)
    out = prepare_out(args.out)
    print(f"study {spec.name}: {len(spec.points())} scenarios, solvers {', '.join(spec.solvers)}, "
          f"{spec.repeats} repeat(s) -> {out}", file=sys.stderr)
    outcome = run_study(spec, out, workers=workers, dask=args.dask, fresh=args.fresh,
                        progress=not args.no_progress)
    if not args.no_report:
        from reports.study import write_study_report

        summary = write_study_report(out)
        print(f"report: {out / 'index.html'} and {out / 'README.md'}", file=sys.stderr)
        print(dumps(summary, indent=2))
    return finish(outcome, args.strict)
