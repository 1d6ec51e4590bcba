"""Scenario parsing: defaults, presets, overrides and the checks that name the field."""

import pytest

from problems.errors import ScenarioError
from problems.presets import WEIGHT_PRESETS
from problems.scenario import DEFAULT_EPSILON_REL, parse_scenario

BASE = {"path": {"type": "sinusoid"}, "initial": {"state": [0.5, 0, 0, 0, 0, 0]}}


def _with(**sections):
    data = {k: dict(v) for k, v in BASE.items()}
    for key, value in sections.items():
        data.setdefault(key, {}).update(value)
    return parse_scenario(data)


def test_defaults_follow_the_paper():
    sc = _with()
    assert (sc.horizon, sc.dt, sc.formulation, sc.conventions_name) == (10, 0.1, "ws", "paper")
    assert sc.weights == WEIGHT_PRESETS["paper-ws"] and sc.steps == 200
    assert (sc.conventions.vs_min, sc.conventions.vs_max, sc.force_max) == (0.0, 2.0, (500.0, 500.0, 500.0))
    assert sc.conventions.integrator == "rk4" and sc.conventions.input_reference == "none"
    assert _with(mpc={"formulation": "lo"}).weights == WEIGHT_PRESETS["paper-lo"]


def test_authors_preset_and_single_switches():
    sc = _with(mpc={"conventions": "authors"})
    c = sc.conventions
    assert (c.integrator, c.input_reference, c.stage_range, c.vs_min, c.vs_max) == ("euler", "feedforward", "1..N", -100, 100)
    assert c.feedforward == "code" and _with().conventions.feedforward == "full"
    assert _with(mpc={"conventions": "authors", "feedforward": "full"}).conventions.feedforward == "full"
    with pytest.raises(ScenarioError) as err:
        _with(mpc={"feedforward": "reduced"})
    assert err.value.field == "mpc.feedforward"
    sc = _with(mpc={"conventions": "authors", "integrator": "rk4"}, bounds={"vs_min": 0.0})
    assert sc.conventions.integrator == "rk4" and sc.conventions.input_reference == "feedforward"
    assert sc.conventions.vs_min == 0.0 and sc.conventions.vs_max == 100.0


def test_explicit_weights_replace_the_preset():
    sc = _with(mpc={"Q1": [1, 2, 3, 4, 5, 6, 7], "R2": [1, 1, 1, 1]})
    assert sc.weights.Q1 == (1, 2, 3, 4, 5, 6, 7) and sc.weights.R2 == (1, 1, 1, 1)
    assert sc.weights.Q2 == WEIGHT_PRESETS["paper-ws"].Q2 and sc.weights_name == "paper-ws+custom"


def test_lo_delta():
    lo = {"formulation": "lo"}
    assert _with(mpc=lo).lo_delta(200.0) == pytest.approx(200.0 * (1 + DEFAULT_EPSILON_REL))
    assert _with(mpc={**lo, "epsilon": 5.0}).lo_delta(200.0) == 205.0
    assert _with(mpc={**lo, "epsilon_rel": 0.5}).lo_delta(200.0) == 300.0


@pytest.mark.parametrize("sections,field", [
    ({"mpc": {"formulation": "lo", "epsilon": 1.0, "epsilon_rel": 0.1}}, "mpc.epsilon"),
    ({"mpc": {"formulation": "lo", "epsilon": -1.0}}, "mpc.epsilon"),
    ({"mpc": {"epsilon": 1.0}}, "mpc.epsilon"),
    ({"mpc": {"formulation": "lo", "alpha": 0.5}}, "mpc.alpha"),
    ({"mpc": {"formulation": "lo", "beta": 2.0}}, "mpc.beta"),
    ({"mpc": {"horizon": 10**17}}, "mpc.horizon"),
    ({"vehicle": {"preset": [1]}}, "vehicle.preset"),
    ({"path": {"type": "waypoints", "points": [[0, 0], [1e308, 0], [-1e308, 1]]}}, "path.points"),
    ({"initial": {"sdot": 0.5}}, "initial.sdot"),
    ({"bounds": {"sddot_max": 3.0}}, "bounds.sddot_max"),
    ({"mpc": {"path_dynamics": "second-order"}, "initial": {"sdot": 5.0}}, "initial.sdot"),
    ({"mpc": {"alpha": 1.5}}, "mpc.alpha"),
    ({"mpc": {"beta": 0}}, "mpc.beta"),
    ({"mpc": {"K": [1, 1]}}, "mpc.K"),
    ({"mpc": {"R1": [1, 1, 1, -1]}}, "mpc.R1"),
    ({"mpc": {"integrator": "rk45"}}, "mpc.integrator"),
    ({"mpc": {"conventions": "book"}}, "mpc.conventions"),
    ({"mpc": {"weights": "mine"}}, "mpc.weights"),
    ({"mpc": {"horizon": True}}, "mpc.horizon"),
    ({"mpc": {"u_ref": 0}}, "mpc.u_ref"),
    ({"sim": {"duration": 0}}, "sim.duration"),
    ({"sim": {"steps": 3}}, "sim.steps"),
    ({"initial": {"state": [0, 0, 0, 0, 0, "a"]}}, "initial.state"),
    ({"initial": {"s": float("inf")}}, "initial.s"),
    ({"bounds": {"force_max": [500, 0, 500]}}, "bounds.force_max"),
    ({"bounds": {"vs_min": 1.0, "vs_max": 0.5}}, "bounds.vs_min"),
    ({"vehicle": {"D_u": -1}}, "vehicle.D_u"),
    ({"path": {"type": "circle", "radius": -1}}, "path.radius"),
    ({"plant": {"current": -0.1}}, "plant.current"),
    ({"plant": {"current": 5.5}}, "plant.current"),
    ({"plant": {"current_direction": 90.0}}, "plant.current_direction"),
    ({"plant": {"current": 0.2, "current_direction": 400.0}}, "plant.current_direction"),
    ({"plant": {"mismatch": -0.95}}, "plant.mismatch"),
    ({"plant": {"mismatch": 50}}, "plant.mismatch"),
    ({"plant": {"noise": [0.1] * 5}}, "plant.noise"),
    ({"plant": {"noise": [0.1, 0.1, 0.1, 0.1, 0.1, -0.1]}}, "plant.noise"),
    ({"plant": {"noise_seed": 3}}, "plant.noise_seed"),
    ({"plant": {"noise": [0.1] * 6, "noise_seed": -1}}, "plant.noise_seed"),
    ({"plant": {"noise": [0.1] * 6, "noise_seed": 1.5}}, "plant.noise_seed"),
    ({"plant": {"drift": 1.0}}, "plant.drift"),
])
def test_bad_values_name_their_field(sections, field):
    with pytest.raises(ScenarioError) as err:
        _with(**sections)
    assert err.value.field == field


def test_missing_path_and_state():
    with pytest.raises(ScenarioError) as err:
        parse_scenario({"initial": {"state": [0] * 6}})
    assert err.value.field == "path.type"
    with pytest.raises(ScenarioError) as err:
        parse_scenario({"path": {"type": "line"}})
    assert err.value.field == "initial.state"


def test_scenario_keeps_its_name():
    from problems.scenario import load_builtin

    assert parse_scenario({k: dict(v) for k, v in BASE.items()}, name="mine").name == "mine"
    assert load_builtin("authors-lo-section5").name == "authors-lo-section5"


def test_plant_section():
    """[plant]: the plant differs from the controller's model; the default is the model, measured exactly."""
    import math

    import numpy as np

    from bench.closed_loop import scenario_measurement, scenario_plant
    from problems.problem import state_size

    nominal = _with()
    assert nominal.plant.nominal and nominal.plant.as_table() == {} and scenario_measurement(nominal) is None
    sc = _with(plant={"current": 0.3, "current_direction": 90.0, "mismatch": 0.2, "noise": [0.1] * 6,
                      "noise_seed": 7})
    assert not sc.plant.nominal
    assert sc.plant.current_vector() == pytest.approx((0.0, 0.3), abs=1e-15)
    assert sc.plant.vehicle(sc.vehicle).D_u == pytest.approx(1.2 * sc.vehicle.D_u, rel=1e-15)
    assert _with(plant=sc.plant.as_table()).plant == sc.plant  # the table the study writes parses back
    # At rest with no input only the current moves the vehicle: dt · 0.3 m/s toward +y.
    xi = np.zeros(state_size(sc))
    moved = scenario_plant(sc).step(xi, np.zeros(4))
    assert moved[:2] == pytest.approx((0.0, 0.3 * sc.dt), abs=1e-12)
    assert np.all(scenario_plant(nominal).step(xi, np.zeros(4)) == 0.0)
    # The noise is seeded per run: two runs see the same measurements, another seed others.
    a, b = scenario_measurement(sc), scenario_measurement(sc)
    seen = [a(xi) for _ in range(3)]
    assert all(np.array_equal(x, b(xi)) for x in seen) and not np.array_equal(seen[0], seen[1])
    assert np.all(seen[0][6:] == 0.0) and np.std([x[:6] for x in seen]) > 0
    other = _with(plant={"noise": [0.1] * 6, "noise_seed": 8})
    assert not np.array_equal(scenario_measurement(other)(xi), seen[0])
    assert math.isclose(_with(plant={"noise": [0.0] * 6}).plant.noise[0], 0.0) and _with(
        plant={"noise": [0.0] * 6}).plant.nominal


def test_bad_plant_key_is_one_line_and_exit_2(tmp_path, capsys):
    from bench.cli import main

    f = tmp_path / "bad.toml"
    f.write_text('[path]\ntype = "sinusoid"\n[initial]\nstate = [0.5, 0, 0, 0, 0, 0]\n[plant]\nmismatch = 50\n')
    assert main(["simulate", str(f), "--solver", "ipopt", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: plant.mismatch: ") and err.count("\n") == 1, err
