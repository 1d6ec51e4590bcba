"""Study specs: deterministic expansion, scenario files that `mompc simulate` accepts, bad specs (one line, exit 2)."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from bench.cli import main
from bench.study import builtin_test_set, load_spec, parse_spec
from bench.study.runner import scenario_file
from bench.study.spec import scenario_text
from problems.errors import ScenarioError
from problems.paths import make_path, path_function
from problems.scenario import load_scenario, parse_scenario

SPEC = """
[study]
name = "t"
base = "paper-ws"
solvers = ["ipopt", "sqp-piqp-rti"]
steps = 7
seed = 3

[options.ipopt]
max_iter = 100

[grid]
"path.type" = ["sinusoid", "circle"]
"mpc.horizon" = [10, 20]

[random]
draws = 2
"start.offset" = {uniform = [0.0, 2.0]}
"mpc.beta" = {loguniform = [0.1, 10.0]}
"""


def _spec(text: str = SPEC, **kw):
    return parse_spec(tomllib.loads(text), **kw)


def test_grid_and_draws_expand_deterministically():
    a, b = _spec(), _spec()
    runs = a.runs()
    assert len(a.points()) == 2 * 2 * 2 and len(runs) == 8 * 2
    assert [r.run_key for r in runs] == [r.run_key for r in b.runs()]
    assert len({r.run_key for r in runs}) == len(runs)
    c = _spec(SPEC.replace("seed = 3", "seed = 4"))
    assert {p.scenario_id for p in c.points()} != {p.scenario_id for p in a.points()}
    for p in a.points():
        assert p.scenario["sim"]["duration"] == pytest.approx(0.7)
        assert 0.1 <= p.scenario["mpc"]["beta"] <= 10
        if p.scenario["path"]["type"] == "circle":
            assert p.scenario["path"]["radius"] == 3.0  # the path table reset to the type's defaults
    # Options are part of the key; resolved options are complete.
    ipopt = next(r for r in runs if r.label == "ipopt")
    assert ipopt.resolved_options["max_iter"] == 100 and ipopt.resolved_options["tol"] == 1e-8
    d = _spec(SPEC.replace("max_iter = 100", "max_iter = 101"))
    assert {r.run_key for r in d.runs() if r.label == "ipopt"}.isdisjoint({r.run_key for r in runs if r.label == "ipopt"})


def test_start_keys_place_the_vehicle_relative_to_the_path():
    spec = _spec('[study]\nsolvers = ["ipopt"]\n[grid]\n"path.type" = ["line", "circle", "waypoints"]\n'
                 '"start.offset" = [0.0, 2.0]\n"start.heading_error" = [0.0, 1.0]\n')
    for p in spec.points():
        x, y, psi = p.scenario["initial"]["state"][:3]
        pos, dp = (np.asarray(v).ravel() for v in path_function(make_path(p.scenario["path"]))(0.0)[:2])
        off, err = p.values["start.offset"], p.values["start.heading_error"]
        assert math.hypot(x - pos[0], y - pos[1]) == pytest.approx(off, abs=1e-12)
        assert psi == pytest.approx(math.atan2(dp[1], dp[0]) + err, abs=1e-12)


def test_generated_scenario_files_are_scenarios(tmp_path):
    """Every generated scenario, written out, parses to the scenario the run used, its [plant] section included."""
    spec = parse_spec(builtin_test_set("standard"))
    points = spec.points()
    assert len(points) == 93 and len(spec.runs()) == 93 * len(spec.solvers)
    families = {p.family for p in points}
    assert {"paths", "initial", "horizon", "ws-beta", "lo-epsilon", "presets", "current", "mismatch", "noise"} <= families
    for p in points:
        f = tmp_path / scenario_file(p).split("/")[1]
        text = scenario_text(p)
        f.write_text(text)
        assert load_scenario(f) == parse_scenario(p.tables(), name=f.stem)
        assert load_scenario(f).plant.as_table() == p.plant and load_scenario(f).plant.nominal == (not p.plant)
    with_options = scenario_text(points[0], "ipopt", {"tol": 1e-9})
    assert tomllib.loads(with_options)["solver"] == {"tol": 1e-9}
    assert {p.plant.get("current") for p in points if p.family == "current"} == {0.1, 0.3}
    assert {p.plant.get("mismatch") for p in points if p.family == "mismatch"} == {-0.2, 0.2}
    assert len(parse_spec(builtin_test_set("smoke")).runs()) == 12


@pytest.mark.parametrize("text,field", [
    ('[nope]\na = 1', "nope"),
    ('[study]\nsteps = 0', "study.steps"),
    ('[study]\ntime_limit_s = -1', "study.time_limit_s"),
    ('[study]\nsolvers = ["snopt"]', "study.solvers"),
    ('[study]\nbase = "nowhere"', "study.base"),
    ('[study]\nfoo = 1', "study.foo"),
    ('[grid]\n"mpc.horizon" = [10, 0]', "grid.mpc.horizon"),
    ('[grid]\n"mpc.horizon" = []', "grid.mpc.horizon"),
    ('[grid]\n"mpc.horizn" = [10]', "grid.mpc.horizn"),
    ('[grid]\n"path.type" = ["spiral"]', "grid.path.type"),
    ('[set]\n"plant.mismatch" = 50', "set.plant.mismatch"),
    ('[set]\n"plant.noise" = [1, 2]', "set.plant.noise"),
    ('[grid]\n"plant.current" = [0.1, -0.1]', "grid.plant.current"),
    ('[set]\n"plant.current_direction" = 90.0', "set.plant.current_direction"),
    ('[set]\n"plant.noise_seed" = 2', "set.plant.noise_seed"),
    ('[set]\n"solver.tol" = 1e-9', "set.solver.tol"),
    ('[random]\ndraws = 2\n"mpc.beta" = {gamma = [1, 2]}', "random.mpc.beta"),
    ('[random]\ndraws = 0', "random.draws"),
    ('[options.ipopt]\nnope = 1', "options.ipopt.nope"),
    ('[options.ipopt]\ntol = 5.0', "options.ipopt.tol"),
    ('[[family]]\ngrid = {"mpc.horizon" = [10]}', "family[0].name"),
    ('[grid]\n"mpc.horizon" = [10, 10]', "grid"),
])
def test_bad_specs_name_their_key(tmp_path, capsys, text, field):
    with pytest.raises(ScenarioError) as info:
        _spec(text)
    assert info.value.field == field, str(info.value)
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    assert main(["study", str(spec), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {field}: ") and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def test_bad_command_lines(tmp_path, capsys):
    for argv, expected in ((["study", "--out", str(tmp_path / "o")], "error: spec: "),
                           (["study", "--test-set", "huge", "--out", str(tmp_path / "o")], "error: --test-set: "),
                           (["study", "--test-set", "smoke", "--solvers", "snopt", "--out", str(tmp_path / "o")],
                            "error: --solvers: "),
                           (["study", "--test-set", "smoke", "--workers", "-1", "--out", str(tmp_path / "o")],
                            "error: --workers: ")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(expected) and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def test_plant_keys_of_the_base_and_the_spec_merge(tmp_path):
    """A base scenario's [plant] is the start; the spec's plant.* override it key by key; noise seeds default to the
    study's seed."""
    base = tmp_path / "base.toml"
    base.write_text('[path]\ntype = "line"\n[initial]\nstate = [0.0, 0.5, 0, 0, 0, 0]\n'
                    '[plant]\ncurrent = 0.2\ncurrent_direction = 45.0\nmismatch = 0.1\n')
    spec = tmp_path / "s.toml"
    spec.write_text('[study]\nbase = "base.toml"\nsolvers = ["ipopt"]\nseed = 5\n'
                    '[grid]\n"plant.mismatch" = [0.0, 0.3]\n"plant.noise" = [[0.1, 0.1, 0.0, 0.0, 0.0, 0.0]]\n')
    points = load_spec(spec).points()
    assert [p.plant for p in points] == [
        {"current": 0.2, "current_direction": 45.0, "noise": [0.1, 0.1, 0.0, 0.0, 0.0, 0.0], "noise_seed": 5},
        {"current": 0.2, "current_direction": 45.0, "mismatch": 0.3, "noise": [0.1, 0.1, 0.0, 0.0, 0.0, 0.0],
         "noise_seed": 5}]
    assert "plant" not in points[0].scenario and points[0].structure_key() == points[1].structure_key()
    assert tomllib.loads(scenario_text(points[1]))["plant"] == points[1].plant
    base.write_text(base.read_text().replace("mismatch = 0.1", "mismatch = 20.0"))
    spec.write_text(spec.read_text().replace('"plant.mismatch" = [0.0, 0.3]\n', ""))
    with pytest.raises(ScenarioError) as info:
        load_spec(spec)
    assert info.value.field == "base.plant.mismatch"
