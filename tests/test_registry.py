"""The backend records: one record adds a backend everywhere; options, labels and statistics come from them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.cli import main
from bench.controller import CONTROLLER_STATS
from problems.errors import ScenarioError
from solvers import Backend, Capabilities, backends, configuration, configurations, make_solver, reference, register
from solvers.nlpsol.ipopt import IpoptOptions, IpoptSolver
from tests.helpers import problem_for

DOCS = Path(__file__).resolve().parent.parent / "docs"


def test_one_reference_named_by_its_record():
    refs = [b for b in backends().values() if b.reference_options is not None]
    assert len(refs) == 1 and reference().backend is refs[0]
    assert reference().record()["reference"] and configuration(reference().label).record()["reference"]
    assert reference().options == dict(refs[0].reference_options)  # the reference solve study's tolerance


def test_variant_labels_are_accepted_as_solver_names():
    for config in configurations():
        solver = make_solver(config.label)
        assert solver.name == config.solver
    rti = configuration("sqp-piqp-rti")
    assert rti.closed_loop_only and rti.options == {"mode": "rti"} and rti.record()["approximate"]


def test_options_validate_on_construction():
    with pytest.raises(ScenarioError, match="solver.tol"):
        IpoptOptions(tol=1e12)
    with pytest.raises(ScenarioError, match=r"solver\.nope: unknown option for ipopt"):
        make_solver("ipopt", {"nope": 1})
    with pytest.raises(ScenarioError, match="solver.max_iter"):
        make_solver("sqp-piqp", {"max_iter": 0})
    assert IpoptOptions.from_table({"tol": 1e-9}, "ipopt").tol == 1e-9


def test_declared_statistics_are_the_ones_returned_and_documented():
    """Every stats key a backend returns is declared in its record; every declared key is in formats.md."""
    pb = problem_for("paper-ws", horizon=5)
    z0, P, cold = pb.start()
    from problems.ocp import Scalarization

    formats = (DOCS / "formats.md").read_text()
    for name, b in backends().items():
        for key in b.stats:
            assert f"`{key}`" in formats, f"{name}: stat {key} is not documented"
        if b.availability() is not None:
            continue
        r = make_solver(name).solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold)
        assert set(r.stats) <= set(b.stats), f"{name} returns undeclared stats {set(r.stats) - set(b.stats)}"
    for key in CONTROLLER_STATS:
        assert f"`{key}`" in formats, f"controller stat {key} is not documented"


TOY = Backend(name="toy-ipopt", method="IPOPT under another name (a test of the registry)", options=IpoptOptions,
              factory=IpoptSolver, capabilities=Capabilities(), agreement_tol=1e-6, default=False)


def test_a_toy_backend_is_one_record(tmp_path, capsys):
    """Registered from this module alone, it runs through `mompc compare` and shows in the report."""
    register(TOY)
    out = tmp_path / "cmp"
    assert main(["compare", "--out", str(out), "--solvers", "ipopt,toy-ipopt", "--steps", "5", "--no-scaling"]) == 0
    run = json.loads((out / "results" / "runs" / "paper-ws" / "toy-ipopt" / "run.json").read_text())
    assert run["backend_record"]["name"] == "toy-ipopt" and not run["backend_record"]["reference"]
    assert run["backend_record"]["method"] == TOY.method
    ref = json.loads((out / "results" / "runs" / "paper-ws" / "ipopt" / "run.json").read_text())
    assert ref["backend_record"]["reference"]
    # The same problem, the same solver: the same closed loop.
    toy = np.loadtxt(out / "results" / "runs" / "paper-ws" / "toy-ipopt" / "trajectory.csv", delimiter=",",
                     skiprows=1, usecols=(1, 2))
    ipopt = np.loadtxt(out / "results" / "runs" / "paper-ws" / "ipopt" / "trajectory.csv", delimiter=",",
                       skiprows=1, usecols=(1, 2))
    assert np.allclose(toy, ipopt, atol=1e-9)
    cases = [json.loads(line) for line in (out / "results" / "theorem1.jsonl").read_text().splitlines()]
    assert {c["backend"] for c in cases} == {"ipopt", "toy-ipopt"}
    assert "toy-ipopt" in (out / "index.html").read_text()
