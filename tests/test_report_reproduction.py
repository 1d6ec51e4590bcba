"""REPRODUCTION.md from synthetic reproduce output: the numbers in its prose come from the run files."""

from __future__ import annotations

import pandas as pd
import pytest

from reports.read import EXPERIMENTS, read_table
from reports.reproduction import findings, holding_thrust, write_reproduction_report
from tests.report_fixtures import VEHICLE, write_reproduction


def test_holding_thrust_by_hand():
    assert holding_thrust(VEHICLE, 1.0) == pytest.approx(26.9 + 241.3)  # the Falcon's 268 N
    assert holding_thrust({"X_u": 10.0, "D_u": 100.0}, 2.0) == pytest.approx(20.0 + 400.0)
    assert holding_thrust({"X_u": 10.0, "D_u": 100.0}, -2.0) == pytest.approx(-420.0)


def _experiments(root):
    return read_table(root / "experiments.csv", EXPERIMENTS)


def test_findings_compute_the_thrust_from_run_json(tmp_path):
    root = write_reproduction(tmp_path)
    meta = {"u_ref": 1.0, "vehicle": VEHICLE}
    text = "\n".join(findings(_experiments(root), {"ws-paper-beta1": meta}))
    assert "F_u = X_u u_r + D_u u_r|u_r| = 268 N" in text and "instead of u_r = 1 m/s" in text
    other = {"u_ref": 2.0, "vehicle": {**VEHICLE, "X_u": 10.0, "D_u": 100.0}}
    text = "\n".join(findings(_experiments(root), {"ws-paper-beta1": other}))
    assert "= 420 N" in text and "268" not in text and "instead of u_r = 2 m/s" in text
    text = "\n".join(findings(_experiments(root), {"ws-paper-beta1": {"u_ref": 1.0}}))
    assert "not recorded in this run's run.json" in text and " N of thrust" not in text
    assert "at ε = 0.01 J1*" in text and "at ε = 1 J1*" in text and "absolute ε = 100 gives 0.740 m/s" in text
    assert "at the price of 82 increases" in text


def test_reproduction_report(tmp_path):
    root = write_reproduction(tmp_path / "rep", u_ref=0.8)
    report = write_reproduction_report(root)
    md = report.read_text()
    thrust = 26.9 * 0.8 + 241.3 * 0.8 * 0.8
    assert f"= {thrust:.0f} N of thrust" in md and "instead of u_r = 0.8 m/s" in md
    assert "1 of 2 claim checks hold with ipopt" in md
    assert "Claims that hold: ipopt: 1 of 2, fastqp: 1 of 2." in md
    assert "\\|ū − u_r\\| ≤ 0.05 m/s" in md  # a "|" in a cell is escaped
    assert "| ws-paper-beta1 | WS as printed | ws | paper | none |  | 0.7968 |" in md
    for name in ("fig1_ws_paths_paper.png", "fig3_ws_inputs_authors.png", "fig7_lo_values_paper.png",
                 "solve_times.png"):
        assert (root / "figures" / name).stat().st_size > 5000 and f"figures/{name}" in md


def test_claims_without_solver_column_take_the_runs_solver(tmp_path):
    root = write_reproduction(tmp_path / "rep", vehicle=None, solver_column=False)
    md = write_reproduction_report(root).read_text()
    assert "claim checks hold with ipopt" in md and "Claims by backend" not in md
    assert "vehicle parameters are not recorded" in md
    claims = pd.read_csv(root / "claims.csv")
    assert "solver" not in claims.columns
