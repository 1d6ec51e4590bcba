"""The hostile-input cases of the reliability issue that no other test reproduces, one test each.

Each case goes through the command the issue names and asserts the fixed behaviour: one line
``error: …`` and exit code 2, a recorded run status, or no partial file. Result files come from
tests/report_fixtures.py; a damaged run directory is resealed (``seal``) where the damage is meant
to reach the typed reader rather than stop at the manifest's hashes.
"""

from __future__ import annotations

import functools
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from bench.cli import main
from tests.report_fixtures import seal, write_results
from tests.test_reliability import BASE

PNG_END = b"IEND\xaeB`\x82"  # the last chunk of every complete PNG file



def _scenario(tmp_path: Path, body: str = BASE, name: str = "s.toml") -> str:
    path = tmp_path / name
    path.write_text(body)
    return str(path)


def _refused(capsys, argv: list[str], *fragments: str) -> str:
    """Run ``argv``: exit code 2 and one ``error:`` line holding every fragment."""
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and all(f in err for f in fragments), err
    return err


def _report_refused(capsys, tmp_path: Path, src: Path, *fragments: str) -> None:
    out = tmp_path / "out"
    _refused(capsys, ["report", str(src), "--out", str(out)], *fragments)
    assert not out.exists() or not any(p.is_file() and p.stat().st_size for p in out.rglob("*"))


def _run_dir(src: Path, solver: str = "ipopt") -> Path:
    return src / "runs" / "synt-ws" / solver


def _edit_json(path: Path, change) -> None:
    path.write_text(json.dumps(change(json.loads(path.read_text()))))


def _edit_cell(path: Path, column: str, value: str, line: int = 1) -> None:
    rows = [r.split(",") for r in path.read_text().splitlines()]
    rows[line][rows[0].index(column)] = value
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")


# mompc report on malformed result files (the nine tracebacks)

def test_report_benchmarks_not_a_list(tmp_path, capsys):
    """`benchmarks` not a list … in a benchmark JSON."""
    src = write_results(tmp_path / "in")
    _edit_json(src / "bench.json", lambda d: {**d, "benchmarks": {"a": 1}})
    _report_refused(capsys, tmp_path, src, "bench.json: benchmarks: ")


def test_report_benchmark_stats_not_a_dict(tmp_path, capsys):
    """… or `stats` not a dict, in a benchmark JSON."""
    src = write_results(tmp_path / "in")
    _edit_json(src / "bench.json", lambda d: {**d, "benchmarks": [{**d["benchmarks"][0], "stats": [0.1, 0.2]}]})
    _report_refused(capsys, tmp_path, src, "bench.json: benchmarks[0].stats: ")


def test_report_pareto_csv_missing_its_columns(tmp_path, capsys):
    """a `pareto.csv` missing its columns."""
    src = write_results(tmp_path / "in")
    (src / "pareto.csv").write_text("trace,J1\nws,1.0\n")
    _report_refused(capsys, tmp_path, src, "pareto.csv: ", "lacks column")


@pytest.mark.parametrize("key", ["dt", "force_max"])
def test_report_run_json_abc(tmp_path, capsys, key):
    """`"dt": "abc"` or `"force_max": "abc"` in `run.json`."""
    src = write_results(tmp_path / "in")
    _edit_json(_run_dir(src) / "run.json", lambda d: {**d, key: "abc"})
    seal(_run_dir(src))
    _report_refused(capsys, tmp_path, src, f"run.json: {key}: ")


def test_report_run_json_being_5(tmp_path, capsys):
    """… or `run.json` being `5`."""
    src = write_results(tmp_path / "in")
    (_run_dir(src) / "run.json").write_text("5")
    seal(_run_dir(src))
    _report_refused(capsys, tmp_path, src, "run.json: top level: ")


@pytest.mark.parametrize("file, column", [("scaling.csv", "median_step_s"), ("solves.csv", "solve_time_s")])
def test_report_non_numeric_scaling_or_solves_cell(tmp_path, capsys, file, column):
    """non-numeric `scaling.csv` or `solves.csv` cells."""
    src = write_results(tmp_path / "in")
    _edit_cell(src / file, column, "fast", line=2)
    _report_refused(capsys, tmp_path, src, f"{file}: {column}: line 3: 'fast' is not a number")


def test_report_summary_json_being_a_list(tmp_path, capsys):
    """`summary.json` being a list."""
    src = write_results(tmp_path / "in")
    (_run_dir(src) / "summary.json").write_text("[5, 0, 0.01]")
    seal(_run_dir(src))
    _report_refused(capsys, tmp_path, src, "summary.json: top level: ")


# the scenario parser

@pytest.mark.parametrize("command", ["simulate", "theorem1"])
def test_deeply_nested_scenario_arrays(tmp_path, capsys, command):
    """a `RecursionError` from 500-deep nested arrays in a scenario (tomllib), in `solve`, `simulate` and `theorem1`.

    `solve` is in tests/test_reliability.py; the other two commands read the scenario on their own paths.
    """
    deep = _scenario(tmp_path, "x = " + "[" * 500 + "]" * 500 + "\n", "deep.toml")
    out = tmp_path / "o"
    argv = [command, deep] + (["--out", str(out)] if command == "simulate" else [])
    _refused(capsys, argv, "error: scenario: invalid TOML")
    assert not out.exists()


# accepted silently

def _cut_inside_last_cell(run: Path, keep_rows: int) -> None:
    """trajectory.csv cut in the middle of a data row's last number: the row keeps all its fields."""
    lines = (run / "trajectory.csv").read_text().splitlines()
    last = lines[keep_rows]
    assert last[-2:] == ".5"  # ctrl_J_alpha = 1.5, cut to "1"
    (run / "trajectory.csv").write_text("\n".join(lines[:keep_rows]) + "\n" + last[:-2])


def test_trajectory_cut_mid_row(tmp_path, capsys):
    """a `trajectory.csv` cut mid-row, read as 2 steps while `summary.json` says 5 (the manifest as written)."""
    src = write_results(tmp_path / "in")
    _cut_inside_last_cell(_run_dir(src), 2)
    _report_refused(capsys, tmp_path, src, "trajectory.csv: rows: 2, but summary.json says 5 steps")


def test_trajectory_cut_mid_row_with_a_matching_manifest(tmp_path):
    """a `trajectory.csv` cut mid-row, read as 2 steps while `summary.json` says 5 (a manifest that matches the cut).

    Read with the report's loader, not rendered: while the bug stands the whole report would be drawn.
    """
    from reports.comparison import load_results
    from reports.read import ResultFileError

    src = write_results(tmp_path / "in")
    _cut_inside_last_cell(_run_dir(src), 2)
    seal(_run_dir(src))
    with pytest.raises(ResultFileError, match="trajectory.csv"):
        load_results([src])


@pytest.mark.parametrize("file", ["trajectory.csv", "summary.json"])
def test_numbers_replaced_by_xx(tmp_path, capsys, file):
    """numbers replaced by `xx`."""
    src = write_results(tmp_path / "in")
    path = _run_dir(src) / file
    if file == "summary.json":
        _edit_json(path, lambda d: {k: "xx" for k in d})
    else:
        for line in range(1, 7):
            _edit_cell(path, "x", "xx", line)
    seal(_run_dir(src))
    _report_refused(capsys, tmp_path, src, f"{file}: ", "xx")


def test_theorem1_jsonl_holding_5(tmp_path, capsys):
    """a `theorem1.jsonl` holding `5`."""
    src = write_results(tmp_path / "in")
    (src / "theorem1.jsonl").write_text("5\n")
    _report_refused(capsys, tmp_path, src, "theorem1.jsonl: line 1")


@pytest.mark.parametrize("argv", [
    ["report", "{src}", "--out", ""],
    ["reproduce", "--out", ""],
    ["compare", "--out", "", "--scenarios", "paper-ws", "--steps", "1"],
    ["study", "--test-set", "smoke", "--out", ""],
], ids=lambda a: a[0])
def test_out_empty_is_an_error(tmp_path, capsys, monkeypatch, argv):
    """`--out ''`, which writes into the current directory (simulate is in tests/test_reliability.py)."""
    src = write_results(tmp_path / "in")
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    _refused(capsys, [a.replace("{src}", str(src)) for a in argv], "error: --out: must name a directory")
    assert not any(cwd.iterdir())


def test_initial_surge_1e6_in_simulate(tmp_path, capsys):
    """an initial surge of 1e6 m/s, which gives a 3-row `trajectory.csv` ending in `-inf`."""
    fast = _scenario(tmp_path, BASE.replace("[0.0, 0.5, 0.0, 0.0, 0.0, 0.0]", "[0, 0.5, 0, 1e6, 0, 0]"))
    out = tmp_path / "o"
    _refused(capsys, ["simulate", fast, "--out", str(out)], "error: initial.state: u = 1e+06 m/s")
    assert not out.exists()


# half-written and stale files

class _Killed(KeyboardInterrupt):
    """Stands in for a SIGKILL at one point of a command (the CLI answers it with exit code 130)."""


def _stop_in_closed_loop(monkeypatch) -> None:
    import bench.closed_loop

    def killed(*args, **kwargs):
        raise _Killed

    monkeypatch.setattr(bench.closed_loop, "run_closed_loop", killed)


def _stop_in_figures(monkeypatch) -> None:
    """The PNG encoder writes half of its file, then the process dies."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    encode = FigureCanvasAgg.print_png

    @functools.wraps(encode)  # savefig passes the keywords that the wrapped signature names
    def half_then_killed(self, target, *, metadata=None, pil_kwargs=None):
        buf = io.BytesIO()
        encode(self, buf, metadata=metadata, pil_kwargs=pil_kwargs)
        data = buf.getvalue()[: len(buf.getvalue()) // 2]
        if isinstance(target, (str, os.PathLike)):
            with open(target, "wb") as fh:
                fh.write(data)
        else:
            target.write(data)
        raise _Killed

    monkeypatch.setattr(FigureCanvasAgg, "print_png", half_then_killed)


@pytest.mark.parametrize("command", ["simulate", "report"])
def test_a_kill_leaves_no_empty_output_file(tmp_path, capsys, monkeypatch, command):
    """A SIGKILL leaves partial CSVs and 0-byte `index.html` and PNG files."""
    out = tmp_path / "o"
    if command == "simulate":
        _stop_in_closed_loop(monkeypatch)
        argv = ["simulate", _scenario(tmp_path), "--out", str(out)]
    else:
        _stop_in_figures(monkeypatch)
        argv = ["report", str(write_results(tmp_path / "in")), "--out", str(out)]
    assert main(argv) == 130, capsys.readouterr().err
    empty = [p.name for p in out.rglob("*") if p.is_file() and p.stat().st_size == 0]
    assert not empty, empty


def test_a_kill_leaves_no_partial_png(tmp_path, capsys, monkeypatch):
    """A SIGKILL leaves partial CSVs and 0-byte `index.html` and PNG files (a figure killed mid-encoding)."""
    _stop_in_figures(monkeypatch)
    out = tmp_path / "o"
    assert main(["report", str(write_results(tmp_path / "in")), "--out", str(out)]) == 130, capsys.readouterr().err
    partial = [p.name for p in out.rglob("*.png") if not p.read_bytes().endswith(PNG_END)]
    assert not partial, partial


def test_a_kill_during_a_write_leaves_the_old_file(tmp_path, capsys, monkeypatch):
    """Every output is opened in place with `"w"`; there is no rename anywhere (a kill between write and rename)."""
    src = tmp_path / "in"
    src.mkdir()
    (src / "scaling.csv").write_text("scenario,solver,horizon,median_step_s\nw,a,10,0.01\nw,a,20,0.02\n")
    out = tmp_path / "o"
    assert main(["report", str(src), "--out", str(out)]) == 0
    capsys.readouterr()
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.suffix in (".html", ".md")}
    assert before

    def killed(src_name, dst_name):
        raise _Killed

    monkeypatch.setattr(os, "replace", killed)
    assert main(["report", str(src), "--out", str(out)]) == 130
    assert {p: p.read_bytes() for p in before} == before
    assert not [p.name for p in out.rglob("*") if p.name.endswith(".tmp")]


def test_a_killed_run_in_a_reused_directory(tmp_path, capsys, monkeypatch):
    """A killed run in a reused directory sits beside the previous run's `summary.json`, and `mompc report` then shows
    a 24-step run as the old scenario, "100 % success"."""
    import bench.closed_loop
    from reports.runs import load_run

    out = tmp_path / "run"
    scenario = _scenario(tmp_path)
    assert main(["simulate", scenario, "--out", str(out)]) == 0
    assert len(load_run(out).traj) == 6
    write_json = bench.closed_loop.write_json

    def killed_at_summary(path, value):
        if Path(path).name == "summary.json":
            raise _Killed
        write_json(path, value)

    monkeypatch.setattr(bench.closed_loop, "write_json", killed_at_summary)
    other = _scenario(tmp_path, BASE.replace("duration = 0.5", "duration = 0.3"), "other.toml")
    assert main(["simulate", other, "--out", str(out)]) == 130
    capsys.readouterr()
    _refused(capsys, ["report", str(out), "--out", str(tmp_path / "r1")], "error: RESULTS: ", str(out))


# divergence not reported

def test_cgmres_20_m_off_the_path_heading_reversed(tmp_path, capsys):
    """From a start 20 m off the path with the heading reversed, `pmp-cgmres` on `authors-ws` reports 0 failed steps
    while ending 31 m from the path."""
    from tests.helpers import SCENARIOS

    body = (SCENARIOS / "authors-ws.toml").read_text()
    body = body.replace("state = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]", f"state = [0.0, 20.0, {math.pi!r}, 0.0, 0.0, 0.0]")
    body = body.replace("duration = 20.0", "duration = 1.0")
    assert "20.0, 3.14" in body and "duration = 1.0" in body
    out = tmp_path / "o"
    assert main(["simulate", _scenario(tmp_path, body), "--solver", "pmp-cgmres", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    rows = (out / "trajectory.csv").read_text().splitlines()
    header = rows[0].split(",")
    cells = [r.split(",") for r in rows[1:-1]]
    failed = [c[header.index("status")] for c in cells if c[header.index("success")] != "True"]
    assert summary["failed_steps"] == len(failed) > 0, summary
    assert all(s.startswith("continuation drift") for s in failed), failed
    assert f"{summary['failed_steps']} failed" in capsys.readouterr().err


def test_initial_velocities_10_5_3(tmp_path, capsys):
    """With a plant state that diverges (initial velocities 10, 5, 3), runs stop early with `-inf` rows, and the
    command exits 0."""
    fast = _scenario(tmp_path, BASE.replace("[0.0, 0.5, 0.0, 0.0, 0.0, 0.0]", "[0, 0.5, 0, 10, 5, 3]"))
    out = tmp_path / "o"
    _refused(capsys, ["simulate", fast, "--out", str(out)], "error: initial.state: u = 10 m/s")
    assert not out.exists()


def _simulate_a_plant_that_goes_non_finite(tmp_path: Path, monkeypatch, *extra: str) -> tuple[int, Path]:
    """`mompc simulate` on a plant whose state becomes -inf at the third step: (exit code, run directory)."""
    import bench.closed_loop

    make_plant = bench.closed_loop.scenario_plant

    class Diverging:
        def __init__(self, scenario):
            self.plant, self.calls = make_plant(scenario), 0

        def step(self, xi, omega):
            self.calls += 1
            nxt = self.plant.step(xi, omega)
            return np.full_like(nxt, -np.inf) if self.calls == 3 else nxt

    monkeypatch.setattr(bench.closed_loop, "scenario_plant", Diverging)
    out = tmp_path / "o"
    return main(["simulate", _scenario(tmp_path), "--out", str(out), *extra]), out


def test_a_plant_state_that_goes_non_finite(tmp_path, capsys, monkeypatch):
    """… runs stop early with `-inf` rows, and the command exits 0 (a plant that diverges within the limits)."""
    rc, out = _simulate_a_plant_that_goes_non_finite(tmp_path, monkeypatch, "--strict")
    assert rc == 1
    assert "run non_finite" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run_status"] == "non_finite" and summary["steps"] == 3, summary
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 and "inf" not in "".join(rows).lower()
    assert "non_finite" in rows[3]


def test_a_non_finite_run_still_writes_its_path(tmp_path, capsys, monkeypatch):
    """… runs stop early with `-inf` rows (path.csv of such a run: the path up to where the state was finite)."""
    from reports.runs import load_run

    rc, out = _simulate_a_plant_that_goes_non_finite(tmp_path, monkeypatch)
    assert rc == 0, capsys.readouterr().err
    path = load_run(out).path
    assert len(path) > 1 and np.isfinite(path[["s", "x", "y"]].to_numpy(dtype=float)).all()
