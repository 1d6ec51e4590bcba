"""The mompc command: outputs of solve and simulate, and bad input (one line, exit code 2)."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench.cli import main
from tests.helpers import SCENARIOS

BASE = """
[path]
type = "sinusoid"
[mpc]
horizon = 10
[initial]
state = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]
[sim]
duration = 1.0
"""


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


BAD = [
    ('[path]\ntype = "spiral"\n[initial]\nstate = [0,0,0,0,0,0]', "error: path.type:"),
    (BASE.replace("horizon = 10", "horizon = 0"), "error: mpc.horizon:"),
    (BASE.replace("horizon = 10", "horizon = -3"), "error: mpc.horizon:"),
    (BASE.replace("horizon = 10", "horizon = 2.5"), "error: mpc.horizon:"),
    (BASE.replace("horizon = 10", "dt = 0.0"), "error: mpc.dt:"),
    (BASE.replace("horizon = 10", "dt = -0.1"), "error: mpc.dt:"),
    (BASE.replace("[0.5, 0.0,", "[nan, 0.0,"), "error: initial.state:"),
    (BASE.replace("[0.5, 0.0,", "[0.0,"), "error: initial.state:"),
    (BASE.replace("[initial]\nstate = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]", "[initial]"), "error: initial.state:"),
    (BASE.replace("horizon = 10", "horizn = 10"), "error: mpc.horizn: unknown key"),
    (BASE + "[extra]\na = 1\n", "error: extra: unknown section"),
    (BASE + "[bounds]\nvs_min = 3.0\nvs_max = 1.0\n", "error: bounds.vs_min:"),
    (BASE + "[bounds]\nforce_max = [500, 500]\n", "error: bounds.force_max:"),
    (BASE.replace("horizon = 10", 'formulation = "pareto"'), "error: mpc.formulation:"),
    (BASE.replace("horizon = 10", "Q1 = [1, 2]"), "error: mpc.Q1:"),
    (BASE + "[solver]\nfoo = 1\n", "error: solver.foo:"),
    (BASE + "[solver]\ntol = -1.0\n", "error: solver.tol:"),
    (BASE + "[solver]\ntol = nan\n", "error: solver.tol:"),
    (BASE + "[solver]\nmax_iter = -5\n", "error: solver.max_iter:"),
    (BASE + '[solver]\nlinear_solver = "ma27"\n', "error: solver.linear_solver:"),
    (BASE + '[solver]\nwarm_start = "yes"\n', "error: solver.warm_start:"),
    (BASE.replace('type = "sinusoid"', 'type = "circle"'), "error: path.radius:"),
    ("[path\ntype = 1", "error: scenario: invalid TOML"),
    (BASE.replace("duration = 1.0", "duration = 1e308"), "error: sim.duration:"),
    (BASE.replace("horizon = 10", "dt = 1e-300"), "error: sim.duration:"),
    (BASE.replace("horizon = 10", "horizon = 5000"), "error: mpc.horizon:"),
    (BASE.replace("[0.5, 0.0,", "[1e308, 0.0,"), "error: initial.state: magnitude"),
    (BASE.replace("horizon = 10", "Q1 = [1e300, 1, 1, 1, 1, 1, 1]"), "error: mpc.Q1: magnitude"),
]


@pytest.mark.parametrize("text,expected", BAD, ids=[e for _, e in BAD])
def test_bad_scenarios_give_one_line_and_exit_2(tmp_path, capsys, text, expected):
    for command in (["solve"], ["simulate"]):
        argv = [*command, _write(tmp_path, text)] + (["--out", str(tmp_path / "o")] if command == ["simulate"] else [])
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(expected), err
        assert err.count("\n") == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv,expected", [
    (["solve", "missing.toml"], "error: scenario: file not found"),
    (["solve", "{base}", "--solver", "snopt"], "error: --solver: unknown solver 'snopt'"),
    (["reproduce", "--out", "x", "--solver", "snopt"], "error: --solver: unknown solver 'snopt'"),
    (["frobnicate"], "error: argument command: invalid choice"),
    (["simulate", "{base}"], "error: the following arguments are required: --out"),
    (["simulate", "{base}", "--out", "{base}"], "error: --out: "),
    (["reproduce", "--out", "{tmp}/r", "--duration", "-1"], "error: --duration: must be > 0"),
    (["reproduce", "--out", "{tmp}/r", "--duration", "inf"], "error: --duration: must be finite"),
    (["reproduce", "--out", "{tmp}/r", "--duration", "1e7"], "error: --duration: gives"),
    (["simulate", "{base}", "--out", "{tmp}/blocked"], "error: --out: cannot write"),
    (["theorem1", "{base}", "--epsilon", "-1"], "error: --epsilon: must be >= 0"),
    (["theorem1", "{base}", "--solver", "snopt"], "error: --solver: unknown name(s) snopt"),
    (["compare", "--out", "{tmp}/r", "--scenarios", "nowhere"], "error: --scenarios: unknown name(s) nowhere"),
    (["compare", "--out", "{tmp}/r", "--steps", "0"], "error: --steps: "),
    (["report", "{tmp}/none", "--out", "{tmp}/r"], "error: RESULTS: "),
])
def test_bad_command_lines(tmp_path, capsys, argv, expected):
    base = _write(tmp_path, BASE)
    (tmp_path / "blocked" / "trajectory.csv").mkdir(parents=True)  # the first output file cannot be written
    try:
        rc = main([a.replace("{base}", base).replace("{tmp}", str(tmp_path)) for a in argv])
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith(expected), err
    assert err.count("\n") == 1
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())


def test_subprocess_prints_no_traceback(tmp_path):
    bad = _write(tmp_path, BASE.replace("horizon = 10", "horizon = -1"))
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "solve", bad], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr == "error: mpc.horizon: must be an integer in [1, 200], got -1\n"
    assert "Traceback" not in proc.stderr + proc.stdout


@pytest.mark.parametrize("formulation", ["ws", "lo"])
def test_solve_json_contract(tmp_path, capsys, formulation):
    path = _write(tmp_path, BASE.replace("horizon = 10", f'horizon = 8\nformulation = "{formulation}"'))
    assert main(["solve", path, "--solver", "ipopt", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("status", "success", "solver", "formulation", "conventions", "J1", "J2", "objective", "alpha", "nu",
                "J1_star", "delta", "U", "X", "s_r", "sdot_r", "iterations", "solve_time_s", "stages"):
        assert key in out
    assert out["success"] is True and out["formulation"] == formulation and out["conventions"] == "paper"
    assert len(out["U"]) == 8 and all(len(u) == 4 for u in out["U"])
    assert len(out["X"]) == 9 and all(len(x) == 7 for x in out["X"])
    assert len(out["s_r"]) == len(out["sdot_r"]) == 9
    assert out["X"][0] == [0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    if formulation == "ws":
        assert out["nu"] is None and out["J1_star"] is None and 0.5 <= out["alpha"] < 1
        assert out["objective"] == pytest.approx(out["alpha"] * out["J1"] + (1 - out["alpha"]) * out["J2"])
        assert [s["stage"] for s in out["stages"]] == ["ws"]
    else:
        assert out["alpha"] is None and out["nu"] >= 0
        assert out["J1"] <= out["delta"] * (1 + 1e-8) and out["delta"] > out["J1_star"]
        assert out["objective"] == pytest.approx(out["J2"])
        assert [s["stage"] for s in out["stages"]] == ["lo1", "lo2"]
        assert out["solve_time_s"] == pytest.approx(sum(s["solve_time_s"] for s in out["stages"]))


def test_solver_failure_exits_1_with_json(tmp_path, capsys):
    path = _write(tmp_path, BASE + "[solver]\nmax_iter = 2\n")
    assert main(["solve", path, "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["success"] is False and out["status"] == "Maximum_Iterations_Exceeded"


def test_simulate_writes_the_documented_files(tmp_path, capsys):
    path = _write(tmp_path, BASE)
    out_dir = tmp_path / "run"
    assert main(["simulate", path, "--out", str(out_dir)]) == 0
    rows = list(csv.DictReader(open(out_dir / "trajectory.csv")))
    assert len(rows) == 11  # t_0 … t_10
    assert list(rows[0])[:19] == ["t", "x", "y", "psi", "u", "v", "r", "s", "Fu", "Fv", "Fr", "vs", "alpha", "nu",
                                  "J1", "J2", "solve_time_s", "status", "success"]
    assert rows[-1]["Fu"] == "" and rows[-1]["alpha"] == ""
    assert float(rows[-1]["t"]) == pytest.approx(1.0)
    assert all(r["success"] == "True" for r in rows[:-1])
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["steps"] == 10 and summary["failed_steps"] == 0
    assert set(summary) >= {"final_path_error", "rms_path_error_second_half", "mean_surge_last_5s", "max_abs_force",
                            "min_vs", "median_solve_time_s", "p95_solve_time_s", "max_solve_time_s"}
    assert json.loads((out_dir / "run.json").read_text())["formulation"] == "ws"
    assert (out_dir / "path.csv").read_text().startswith("s,x,y\n")


def test_theorem1_json_one_object_per_case(capsys):
    scenario = str(SCENARIOS / "paper-ws.toml")
    assert main(["theorem1", scenario, "--epsilon", "10", "--epsilon", "1e6", "--json"]) == 0
    cases = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [c["epsilon"] for c in cases] == [10.0, 1e6]
    active, inactive = cases
    assert active["active"] and active["nu"] > 0 and active["alpha"] == pytest.approx(active["nu"] / (1 + active["nu"]))
    assert not inactive["active"] and abs(inactive["nu"]) < 1e-6
    for c in cases:
        assert c["backend"] == "ipopt" and c["all_success"]
        assert c["kkt_ws_at_lo"] < 1e-4 and c["warm"]["rel_dU"] < 1e-4
