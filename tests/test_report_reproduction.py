"""REPRODUCTION.md from synthetic reproduce output: the numbers in its prose come from the run files."""

from __future__ import annotations

import shutil

import pandas as pd
import pytest

from reports.read import EXPERIMENTS, read_table
from reports.reproduction import claims_by_variant, findings, holding_thrust, variant_order, write_reproduction_report
from tests.report_fixtures import VEHICLE, seal, write_reproduction, write_run_dir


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


# ------------------------------------------------------------------ claims per variant (mompc reproduce's variants)

SECTION5 = "authors, Section V LO (authors-lo-section5)"
TERMINAL = "paper, Section V LO (paper-lo-terminal)"
FF_FULL = "authors, feedforward = full"
WS_CLAIM, LO_CLAIM = "WS (β = 1): surge settles at u_r", "LO: J1* decreases monotonically"


def _claim(solver, claim, conventions, variant, measured, holds):
    return {"solver": solver, "claim": claim, "conventions": conventions, "variant": variant, "measured": measured,
            "criterion": "|ū − u_r| ≤ 0.05 m/s" if claim == WS_CLAIM else "no increase", "holds": holds}


def _variant_claims():
    """Claims as bench/reproduce.py writes them, the rows shuffled, an unknown variant and a second backend."""
    rows = [_claim("ipopt", LO_CLAIM, "paper", TERMINAL, "5 increases", False),
            _claim("ipopt", WS_CLAIM, "authors", FF_FULL, "0.686 m/s", False),
            _claim("ipopt", LO_CLAIM, "authors", "authors, frobnicate = on", "2 increases", False),
            _claim("ipopt", WS_CLAIM, "paper", "paper", "0.524 m/s", False),
            _claim("ipopt", LO_CLAIM, "authors", SECTION5, "9 increases", False),
            _claim("ipopt", WS_CLAIM, "authors", "authors", "1.000 m/s", True),
            _claim("ipopt", LO_CLAIM, "paper", "paper", "0 increases", True),
            _claim("ipopt", LO_CLAIM, "authors", "authors", "11 increases", False),
            _claim("ipopt", LO_CLAIM, "authors", FF_FULL, "0 increases", True)]
    rows += [_claim("fastqp", c, v, v, "x", v == "paper") for c in (WS_CLAIM, LO_CLAIM) for v in ("paper", "authors")]
    return pd.DataFrame(rows)


def test_claims_pivot_on_variant_in_the_paper_order():
    claims = _variant_claims()
    main = claims[claims.solver == "ipopt"].assign(
        holds=lambda d: d["holds"].map({True: "holds", False: "**does not hold**"}))
    wide = claims_by_variant(main.drop(columns="solver"))
    assert list(wide.columns) == ["claim", "paper", "authors", FF_FULL, SECTION5, TERMINAL,
                                  "authors, frobnicate = on", "criterion"]
    assert list(wide["claim"]) == [LO_CLAIM, WS_CLAIM]  # one row per claim, in the file's order
    lo, ws = wide.iloc[0], wide.iloc[1]
    assert lo["paper"] == "0 increases (holds)" and lo["authors"] == "11 increases (**does not hold**)"
    assert lo[SECTION5] == "9 increases (**does not hold**)" and lo[TERMINAL] == "5 increases (**does not hold**)"
    assert ws["authors"] == "1.000 m/s (holds)" and ws[FF_FULL] == "0.686 m/s (**does not hold**)"
    assert pd.isna(ws[SECTION5]) and pd.isna(ws[TERMINAL])  # no WS under a Section V LO
    assert ws["criterion"] == "|ū − u_r| ≤ 0.05 m/s" and lo["criterion"] == "no increase"
    assert variant_order(["x", "authors", SECTION5, "paper", "x"]) == ["paper", "authors", SECTION5, "x"]


def test_reproduction_report_with_variants(tmp_path):
    root = write_reproduction(tmp_path / "rep")
    _variant_claims().to_csv(root / "claims.csv", index=False)
    write_run_dir(root / "runs" / "ws-authors-ff-full-beta1", "authors-ws", "ipopt", label="ws-authors-ff-full-beta1",
                  switches={"feedforward": "full"}, backend=None, backend_record=None)
    traj = pd.read_csv(root / "runs" / "ws-authors-ff-full-beta1" / "trajectory.csv")
    traj.loc[0, ["vs", "Fr"]] = [1.58018, -497.4905]
    traj.to_csv(root / "runs" / "ws-authors-ff-full-beta1" / "trajectory.csv", index=False)
    seal(root / "runs" / "ws-authors-ff-full-beta1")
    write_run_dir(root / "runs" / "lo-authors-section5", "authors-lo-section5", "ipopt", label="lo-authors-section5",
                  formulation="lo", coordinates="error", switches={"path_dynamics": "second-order"},
                  backend=None, backend_record=None)
    exp = pd.read_csv(root / "experiments.csv")
    exp.insert(4, "variant", exp["conventions"])
    exp.loc[exp.run == "ws-paper-beta1-feedforward", "variant"] = "paper, input_reference = feedforward"
    extra = pd.DataFrame([{"run": "lo-authors-section5", "purpose": "LO as Section V's problem", "formulation": "lo",
                           "conventions": "authors", "variant": SECTION5, "input_reference": "feedforward",
                           "epsilon": "Theorem 3, ≤ 15, + 5", "mean_surge_last_5s": 0.7384, "J1_star_increases": 9,
                           "convergence_time_s": 0.8, "failed_steps": 0}])
    exp = pd.concat([exp, extra], ignore_index=True)
    exp.insert(6, "feedforward", "code")
    exp.insert(7, "coordinates", ["error" if r.endswith("section5") else "plant" for r in exp.run])
    exp["J1_star_increases"] = exp["J1_star_increases"].astype("Int64")
    exp.to_csv(root / "experiments.csv", index=False)

    md = write_reproduction_report(root).read_text()
    assert "3 of 9 claim checks hold with ipopt, over all variants" in md
    assert f"- `{SECTION5}`: 0 of 1 claim checks hold with ipopt" in md and "- `authors`: 1 of 2" in md
    assert (f"| claim | paper | authors | {FF_FULL} | {SECTION5} | {TERMINAL} | authors, frobnicate = on | criterion |"
            in md)
    assert (f"| {WS_CLAIM} | 0.524 m/s (**does not hold**) | 1.000 m/s (holds) | 0.686 m/s (**does not hold**) "
            "|  |  |") in md
    # the other backend ran paper and authors only: compared there, counted there
    assert ("Claims that hold: ipopt: 2 of 4, fastqp: 2 of 4. On the variants every backend ran "
            "(`paper`, `authors`).") in md
    # the first step from row 0 of the trajectories; the authors' code's numbers quoted as external
    assert "`ws-authors-beta1`: v_s = 0.500, F_r = 1.0 N·m" in md
    assert "`ws-authors-ff-full-beta1` (feedforward = full): v_s = 1.580, F_r = −497.5 N·m" in md
    assert "v_s = 1.529, F_r = −489.6 N·m (external: measured outside the project" in md
    # the new experiment columns, and the variants against their preset
    assert (f"| lo-authors-section5 | LO as Section V's problem | lo | authors | {SECTION5} | feedforward | code "
            "| error |") in md
    assert f"`{SECTION5}`, `lo-authors-section5`: surge 0.738 m/s, J1* up in 9 steps" in md
    assert "(`lo-authors`: surge 0.277 m/s, J1* up in 73 steps" in md
    figures = [line for line in md.splitlines() if line.startswith("![")]
    assert len(figures) == 15 + 4  # Figs. 1-7 per preset, solve times, Figs. 4-7 of lo-authors-section5 (no pareto.csv)
    for name in ("fig4_lo_path", "fig5_lo_surge", "fig6_lo_inputs", "fig7_lo_values"):
        assert (root / "figures" / f"{name}_lo-authors-section5.png").stat().st_size > 5000
    # without the Section V run: no extra figures, no section-V line
    shutil.rmtree(root / "runs" / "lo-authors-section5")
    md = write_reproduction_report(root).read_text()
    assert md.count("![") == 15 and "lo-authors-section5.png" not in md
