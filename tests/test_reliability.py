"""Hostile input and runs that go wrong: one clear line and exit 2, or a recorded status; nothing half-written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.cli import main
from bench.closed_loop import divergence_bound, run_closed_loop, write_run
from problems.build import build_problem
from problems.scenario import load_builtin
from solvers import make_solver


def _scenario_file(tmp_path, body: str, name: str = "s.toml"):
    path = tmp_path / name
    path.write_text(body)
    return str(path)


BASE = """
[path]
type = "line"
[mpc]
horizon = 5
[initial]
state = [0.0, 0.5, 0.0, 0.0, 0.0, 0.0]
[sim]
duration = 0.5
"""


@pytest.mark.parametrize("argv,expected", [
    (["simulate", "{s}", "--out", ""], "error: --out: must name a directory"),
    (["solve", "{deep}"], "error: scenario: invalid TOML"),
    (["solve", "{tol}"], "error: solver.tol: must lie in [1e-14, 0.01]"),
    (["solve", "{fast}"], "error: initial.state: u = 1e+06 m/s is outside the model's range"),
    (["solve", "{long}"], "error: mpc.horizon: must be an integer in [1, 200]"),
])
def test_one_line_and_exit_2(tmp_path, capsys, argv, expected):
    files = {
        "{s}": _scenario_file(tmp_path, BASE),
        "{deep}": str(tmp_path / "deep.toml"),
        "{tol}": str(tmp_path / "tol.toml"),
        "{fast}": _scenario_file(tmp_path, BASE.replace("[0.0, 0.5, 0.0, 0.0, 0.0, 0.0]", "[0, 0.5, 0, 1e6, 0, 0]"), "fast.toml"),
    }
    (tmp_path / "long.toml").write_text(BASE.replace("horizon = 5", "horizon = 1000"))
    files["{long}"] = str(tmp_path / "long.toml")
    (tmp_path / "deep.toml").write_text("x = " + "[" * 500 + "]" * 500 + "\n")
    (tmp_path / "tol.toml").write_text(BASE + "[solver]\ntol = 1e12\n")
    rc = main([files.get(a, a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(expected) and len(err.strip().splitlines()) == 1, err


def test_a_diverged_run_ends_with_its_status(tmp_path, capsys):
    """A path error beyond the scenario's bound: the run stops with a status, recorded and summarised."""
    path = _scenario_file(tmp_path, BASE + "max_path_error = 0.01\n")
    out = tmp_path / "run"
    assert main(["simulate", path, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    err = capsys.readouterr().err
    assert summary["run_status"] == "diverged" and summary["steps"] == 1, summary
    assert f"run {summary['run_status']}" in err
    assert main(["simulate", path, "--out", str(out), "--strict"]) == 1


def test_guards_end_the_run_at_the_first_broken_step():
    pb = build_problem(load_builtin("line-lo").with_(horizon=5))
    log = run_closed_loop(pb, make_solver("ipopt"), steps=20, max_path_error=1e-3)
    assert log.status == "diverged" and len(log.rows) < 21
    assert log.rows[-2]["status"].startswith("diverged: path error") and not log.rows[-2]["success"]
    assert log.metrics()["run_status"] == "diverged"
    assert divergence_bound(pb) == pytest.approx(10 * pb.path_error(pb.initial_xi()) + 5.0)


def test_a_reused_run_directory_holds_only_the_new_run(tmp_path):
    pb = build_problem(load_builtin("paper-ws").with_(horizon=5))
    long = run_closed_loop(pb, make_solver("ipopt"), steps=6)
    write_run(long, tmp_path)
    short = run_closed_loop(pb, make_solver("ipopt"), steps=2)
    (tmp_path / "summary.json").write_text("stale")  # a leftover of the first run
    write_run(short, tmp_path)
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == 2
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["complete"] and set(manifest["files"]) == {"trajectory.csv", "summary.json", "path.csv", "run.json"}
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind
    assert np.isfinite(json.loads((tmp_path / "summary.json").read_text())["final_path_error"])


def test_a_run_directory_is_read_only_with_its_manifest(tmp_path):
    """A killed run (no manifest), a file edited afterwards, or run.json of another run: refused, one line each."""
    import shutil

    from reports.read import ResultFileError
    from reports.runs import load_run

    pb = build_problem(load_builtin("paper-ws").with_(horizon=5))
    for name, steps in (("a", 2), ("b", 3)):
        write_run(run_closed_loop(pb, make_solver("ipopt"), steps=steps), tmp_path / name)
    assert len(load_run(tmp_path / "a").traj) == 3
    cases = {
        "killed": (lambda d: (d / "manifest.json").unlink(), r"manifest.json: file: missing"),
        "edited": (lambda d: (d / "summary.json").write_text('{"steps": 2}'), r"summary.json: sha256: differs"),
        "mixed": (lambda d: shutil.copy(tmp_path / "b" / "trajectory.csv", d), r"trajectory.csv: rows: 4, but"),
        "unfinished": (lambda d: (d / "manifest.json").write_text(
            json.dumps({**json.loads((d / "manifest.json").read_text()), "complete": False})), r"complete: not true"),
    }
    for case, (damage, message) in cases.items():
        d = tmp_path / case
        shutil.copytree(tmp_path / "a", d)
        damage(d)
        with pytest.raises(ResultFileError, match=message):
            load_run(d)
        assert main(["report", str(d), "--out", str(tmp_path / f"out-{case}")]) == 2


@pytest.mark.parametrize("name", ["ipopt", "sqp-piqp", "pmp-newton"])
def test_a_solve_past_its_time_limit_is_a_timeout(name):
    """The common option time_limit: the solve stops with status timeout, the closed loop goes on."""
    pb = build_problem(load_builtin("paper-ws").with_(horizon=5))
    make_solver(name).solve(pb.ocp, *pb.start()[:2], *_ws(pb))  # built once: the limit is the solve's
    log = run_closed_loop(pb, make_solver(name, {"time_limit": 1e-9}), steps=3)
    assert [r["status"] for r in log.rows[:-1]] == ["timeout"] * 3 and log.status == "completed"


def _ws(pb):
    from problems.ocp import Scalarization

    return Scalarization((0.5, 0.5)), pb.start()[2]
