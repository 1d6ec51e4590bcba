"""The typed reader of result files (reports.read): types, missing values, one exception with file and field."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from reports.comparison import load_results
from reports.read import (
    BENCHMARK, ENVIRONMENT, PATH, RUN, SCALING, SOLVES, SUMMARY, THEOREM1, TRAJECTORY, ResultFileError, read_json,
    read_jsonl, read_table, true_mask,
)
from reports.runs import load_run
from tests.report_fixtures import VEHICLE, backend_record, write_results

SOLVES_HEAD = "scenario,solver,case,start,success,solve_time_s,objective_gap_rel,kkt,iterations,status,agrees"


def write(tmp_path: Path, name: str, text: str) -> Path:
    f = tmp_path / name
    f.write_text(text)
    return f


def test_booleans_numbers_strings_and_missing_values(tmp_path):
    f = write(tmp_path, "solves.csv", SOLVES_HEAD + "\n"
              "s,a,ws,cold,True,0.001,1e-9,2e-8,3,ok,true\n"
              "s,a,ws,warm,False,nan,,NaN,,,0\n"
              "s,b,ws,cold,,0.002,-1.5,1,4.0,nan,1.0\n")
    df = read_table(f, SOLVES)
    assert df["success"].dtype == "boolean" and df["agrees"].dtype == "boolean"
    assert df["success"].iloc[0] is np.True_ or df["success"].iloc[0] == True  # noqa: E712
    assert df["success"].iloc[1] == False and df["success"].iloc[2] is pd.NA  # noqa: E712
    assert list(df["agrees"]) == [True, False, True]
    assert df["solve_time_s"].dtype == np.float64 and np.isnan(df["solve_time_s"].iloc[1])
    assert df["objective_gap_rel"].tolist()[::2] == [1e-9, -1.5] and np.isnan(df["kkt"].iloc[1])
    assert df["iterations"].dtype == "Int64" and df["iterations"].iloc[2] == 4 and df["iterations"].iloc[1] is pd.NA
    assert df["status"].iloc[0] == "ok" and pd.isna(df["status"].iloc[1]) and pd.isna(df["status"].iloc[2])
    assert list(df.columns) == SOLVES_HEAD.split(",")
    assert true_mask(df["success"]).tolist() == [True, False, False]


def test_trajectory_stat_and_ctrl_columns_are_numbers(tmp_path):
    res = load_results([write_results(tmp_path / "in")])
    traj = res.runs[0].traj
    assert traj["stat_qp_time_s"].dtype == np.float64 and traj["ctrl_J_alpha"].dtype == np.float64
    assert np.isnan(traj["ctrl_J_alpha"].iloc[2]) and traj["ctrl_J_alpha"].iloc[0] == 1.5  # empty cell = NaN
    assert np.isnan(traj["stat_qp_time_s"].iloc[-1])
    assert traj["success"].dtype == "boolean" and traj["success"].iloc[-1] is pd.NA


def test_unknown_columns_are_numbers_when_they_can_be(tmp_path):
    f = write(tmp_path, "scaling.csv", "scenario,solver,horizon,median_step_s,extra_num,extra_text\n"
              "w,a,10,0.1,1.5,x\nw,a,20,0.2,,y\n")
    df = read_table(f, SCALING)
    assert df["extra_num"].dtype == np.float64 and df["extra_text"].tolist() == ["x", "y"]
    assert df["horizon"].tolist() == [10, 20]


@pytest.mark.parametrize("text, field, what", [
    (SOLVES_HEAD + "\ns,a,ws,cold,True,fast,1e-9,2e-8,3,ok,true\n", "solve_time_s", "line 2: 'fast' is not a number"),
    (SOLVES_HEAD + "\ns,a,ws,cold,maybe,0.1,1e-9,2e-8,3,ok,true\n", "success", "line 2: 'maybe' is not a boolean"),
    (SOLVES_HEAD + "\ns,a,ws,cold,True,0.1,1e-9,2e-8,3.5,ok,true\n", "iterations", "line 2: '3.5' is not an integer"),
    (SOLVES_HEAD + "\ns,a,ws,cold,True,0.1,1e-9,2e-8,3,ok,true\ns,a,ws,cold,True\n", "line 3", "cut short"),
    (SOLVES_HEAD + "\ns,a,ws,cold,True,0.1,1e-9,2e-8,3,ok,true,extra\n", "line 2", "too many fields"),
    ("scenario,solver,case,start,success\ns,a,ws,cold,True\n", "solve_time_s", "lacks column(s) solve_time_s"),
    ("scenario,scenario,solver\n", "scenario", "duplicated column"),
    ("", "header", "empty file"),
])
def test_malformed_csv_names_file_and_field(tmp_path, text, field, what):
    f = write(tmp_path, "solves.csv", text)
    with pytest.raises(ResultFileError) as err:
        read_table(f, SOLVES)
    assert str(err.value).startswith(f"{f}: {field}: ") and what in str(err.value)
    assert err.value.file == str(f) and err.value.field == field
    assert isinstance(err.value, ValueError)


def test_missing_file_and_not_utf8(tmp_path):
    with pytest.raises(ResultFileError, match="trajectory.csv: file: missing"):
        read_table(tmp_path / "trajectory.csv", TRAJECTORY)
    f = tmp_path / "path.csv"
    f.write_bytes(b"s,x,y\n\xff\xfe,1,2\n")
    with pytest.raises(ResultFileError, match="path.csv: encoding: not UTF-8"):
        read_table(f, PATH)


RUN_OK = {"formulation": "ws", "u_ref": 1, "force_max": [500, 500, 500], "vs_min": 0, "vs_max": 2, "dt": 0.1,
          "backend_record": backend_record("ipopt"), "vehicle": VEHICLE}


def test_run_json_typed(tmp_path):
    meta = read_json(write(tmp_path, "run.json", json.dumps(RUN_OK)), RUN)
    assert meta["u_ref"] == 1.0 and isinstance(meta["u_ref"], float)
    assert meta["backend_record"]["reference"] is True and meta["vehicle"]["D_u"] == 241.3


@pytest.mark.parametrize("name, schema, data, field, what", [
    ("run.json", RUN, [RUN_OK], "top level", "a list, not an object"),
    ("run.json", RUN, {**RUN_OK, "dt": "abc"}, "dt", '"abc" is a string, not a number'),
    ("run.json", RUN, {k: v for k, v in RUN_OK.items() if k != "u_ref"}, "u_ref", "missing key"),
    ("run.json", RUN, {**RUN_OK, "force_max": [1, 2]}, "force_max", "2 entries, not 3"),
    ("run.json", RUN, {**RUN_OK, "force_max": [1, "x", 3]}, "force_max[1]", "not a number"),
    ("run.json", RUN, {**RUN_OK, "u_ref": True}, "u_ref", "a boolean, not a number"),
    ("run.json", RUN, {**RUN_OK, "backend_record": {**backend_record("ipopt"), "reference": "yes"}},
     "backend_record.reference", "not a boolean"),
    ("run.json", RUN, {**RUN_OK, "backend_record": {**backend_record("ipopt"), "agreement_tol": None}},
     "backend_record.agreement_tol", "null, not allowed"),
    ("run.json", RUN, {**RUN_OK, "vehicle": {k: v for k, v in VEHICLE.items() if k != "D_u"}}, "vehicle.D_u",
     "missing key"),
    ("summary.json", SUMMARY, [1, 2], "top level", "a list, not an object"),
    ("summary.json", SUMMARY, {"steps": 2.5}, "steps", "not an integer"),
    ("bench.json", BENCHMARK, {"machine_info": {}, "benchmarks": {}}, "benchmarks", "an object, not a list"),
    ("bench.json", BENCHMARK, {"machine_info": {}, "benchmarks": [{"name": "b", "stats": [1]}]},
     "benchmarks[0].stats", "a list, not an object"),
    ("bench.json", BENCHMARK, {"machine_info": {}, "benchmarks": [{"name": "b", "stats": {"median": "1"}}]},
     "benchmarks[0].stats.median", "not a number"),
    ("environment.json", ENVIRONMENT, {"date_utc": "x"}, "cpu_model", "missing key"),
])
def test_malformed_json_names_file_and_field(tmp_path, name, schema, data, field, what):
    f = write(tmp_path, name, json.dumps(data))
    with pytest.raises(ResultFileError) as err:
        read_json(f, schema)
    assert str(err.value).startswith(f"{f}: {field}: ") and what in str(err.value), str(err.value)


def test_not_json_and_jsonl_lines(tmp_path):
    with pytest.raises(ResultFileError, match=r"run.json: line 1: not valid JSON"):
        read_json(write(tmp_path, "run.json", "{oops"), RUN)
    f = write(tmp_path, "theorem1.jsonl", json.dumps({"backend": "a", "scenario": "s", "epsilon": 0}) + "\n\n"
              + json.dumps({"backend": "a", "scenario": "s", "epsilon": "big"}) + "\n")
    with pytest.raises(ResultFileError, match=r"theorem1.jsonl: line 3.epsilon: .* not a number"):
        read_jsonl(f, THEOREM1)


def test_load_run_and_load_results_raise_the_one_error(tmp_path):
    src = write_results(tmp_path / "in")
    run_json = src / "runs" / "synt-ws" / "ipopt" / "run.json"
    run_json.write_text(json.dumps({**json.loads(run_json.read_text()), "dt": "abc"}))
    with pytest.raises(ResultFileError, match=r"run.json: dt: \"abc\" is a string, not a number"):
        load_run(run_json.parent)
    with pytest.raises(ResultFileError, match="dt"):
        load_results([src])
    (src / "runs").rename(tmp_path / "gone")
    (src / "bench.json").write_text(json.dumps({"machine_info": {}, "benchmarks": "none"}))
    with pytest.raises(ResultFileError, match=r"bench.json: benchmarks: a string, not a list"):
        load_results([src])


def test_cli_reports_a_malformed_cell_in_one_line(tmp_path, capsys):
    src = write_results(tmp_path / "in")
    traj = src / "runs" / "synt-ws" / "fastqp" / "trajectory.csv"
    lines = [ln.split(",") for ln in traj.read_text().splitlines()]
    lines[3][lines[0].index("solve_time_s")] = "slow"
    traj.write_text("\n".join(",".join(ln) for ln in lines) + "\n")
    assert main(["report", str(src), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: RESULTS:") and "trajectory.csv: solve_time_s: line 4: 'slow' is not a number" in err
    assert len(err.splitlines()) == 1
