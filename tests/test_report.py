"""The comparison report on synthetic result files with known numbers."""

import math

import numpy as np
import pytest

from bench.cli import main
from reports.comparison import (
    benchmark_table, closed_loop_table, format_cell, headline_table, load_results, shifted_geometric_mean, solve_table, write_report,
)
from tests.report_fixtures import QP_SHARE, TIMES, seal, write_results


def test_shifted_geometric_mean_by_hand():
    # (1 ms + 1 ms)(3 ms + 1 ms) = 8 ms²: sqrt(8) − 1 ms.
    assert shifted_geometric_mean([0.001, 0.003]) == pytest.approx(1e-3 * (math.sqrt(8) - 1), rel=1e-12)
    assert shifted_geometric_mean([0.002], shift=0.0) == pytest.approx(0.002)
    assert math.isnan(shifted_geometric_mean([float("nan")]))
    with pytest.raises(ValueError):
        shifted_geometric_mean([-1.0])


@pytest.fixture
def results(tmp_path):
    return load_results([write_results(tmp_path / "in")])


def test_closed_loop_table_every_cell(results):
    t = closed_loop_table(results).set_index("solver")
    assert sorted(t.index) == ["fastqp", "ipopt"]
    ip, fq = t.loc["ipopt"], t.loc["fastqp"]
    assert (ip["steps"], ip["failed_steps"], ip["rt_violations"]) == (5, 0, 1)  # 0.2 s > dt = 0.1 s
    assert (fq["steps"], fq["failed_steps"], fq["rt_violations"]) == (5, 1, 0)
    assert ip["success_rate"] == 1.0 and fq["success_rate"] == pytest.approx(0.8)  # the failure counts
    for row, solver in ((ip, "ipopt"), (fq, "fastqp")):
        times = np.array(TIMES[solver])
        assert row["sgm_ms"] == pytest.approx(1e3 * (np.exp(np.mean(np.log(times + 1e-3))) - 1e-3))
        assert row["median_ms"] == pytest.approx(1e3 * np.median(times))
        assert row["p95_ms"] == pytest.approx(1e3 * np.percentile(times, 95))
        assert row["max_ms"] == pytest.approx(1e3 * times.max())
    assert ip["median_iterations"] == 6 and fq["median_iterations"] == 3
    # the QP solver's time where the trajectory has it, per step: median 0.5 ms of 1 ms steps; shares 0.2 … 0.6
    assert fq["qp_solver_ms"] == pytest.approx(1e3 * np.median(np.array(QP_SHARE["fastqp"]) * TIMES["fastqp"]))
    assert fq["qp_solver_share"] == pytest.approx(np.median(QP_SHARE["fastqp"]))
    assert math.isnan(ip["qp_solver_ms"]) and math.isnan(ip["qp_solver_share"])
    assert ip["rms_path_error_m"] == 0.02 and fq["rms_path_error_m"] == 0.03
    assert ip["speedup_vs_reference"] == 1.0 and fq["speedup_vs_reference"] == pytest.approx(2.0)  # medians 2 ms and 1 ms
    assert ip["scenario"] == fq["scenario"] == "synt-ws"


def test_solve_table_counts_failures(results):
    t = solve_table(results).set_index("solver")
    assert t.loc["fastqp", "solves"] == 2 and t.loc["fastqp", "success_rate"] == 0.5
    assert t.loc["ipopt", "success_rate"] == 1.0
    assert t.loc["ipopt", "max_abs_gap"] == pytest.approx(1e-9)
    assert t.loc["fastqp", "median_abs_gap"] == pytest.approx(2e-7)
    assert t.loc["fastqp", "agree_rate"] == 0.5
    assert t.loc["ipopt", "sgm_ms"] == pytest.approx(3.0)


def test_report_files_and_rendered_cells(results, tmp_path):
    out = tmp_path / "report"
    summary = write_report(results, out)
    page = (out / "index.html").read_text()
    md = (out / "README.md").read_text()
    head = headline_table(closed_loop_table(results))
    assert len(summary["headline"]) == 2
    for _, row in head.iterrows():  # every headline cell appears, formatted, in both renderings
        cells = [format_cell(c, row[c]) for c in head.columns]
        assert "| " + " | ".join(cells) + " |" in md
        assert "".join(f"<td>{c}</td>" for c in cells) in page
    assert "80.0 %" in md and "Test CPU" in page and "abc123" in md
    assert "data:image/png;base64," in page and "src=\"figures" not in page  # self-contained
    for png in ("synt-ws_paths.png", "synt-ws_inputs.png", "synt-ws_solve_times.png", "scaling_synt-ws.png"):
        assert (out / "figures" / png).stat().st_size > 1000
        assert f"figures/{png}" in md
    assert "slope" in md and "1.00" in md  # t ∝ N fits slope 1 for both solvers
    assert "warm solve: synt-ws" in md  # the benchmark table


def test_benchmark_table_ratio_in_the_same_group(results):
    t = benchmark_table(results.benchmarks).set_index("solver")
    assert t.loc["ipopt", "median_ms"] == pytest.approx(3.0) and t.loc["fastqp", "median_ms"] == pytest.approx(0.6)
    assert t.loc["fastqp", "speedup_vs_reference"] == pytest.approx(5.0) and t.loc["ipopt", "speedup_vs_reference"] == 1.0
    assert t.loc["fastqp", "extra_iterations"] == 2 and t.loc["fastqp", "rounds"] == 40


def test_format_cell():
    assert format_cell("success_rate", 0.8) == "80.0 %"
    assert format_cell("median_ms", float("nan")) == "—"
    assert format_cell("max_kkt", 1e-9) == "1.00e-09"
    assert format_cell("steps", np.int64(5)) == "5"


def test_report_cli_errors(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "error: RESULTS:" in capsys.readouterr().err
    bad = tmp_path / "solves.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["report", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: RESULTS:") and "lacks column" in err and len(err.splitlines()) == 1
    assert main(["compare", "--out", str(tmp_path / "o"), "--solvers", "nope"]) == 2
    assert "error: --solvers:" in capsys.readouterr().err


def test_report_cli(tmp_path, capsys):
    src = write_results(tmp_path / "in")
    assert main(["report", str(src), "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "index.html").stat().st_size > 10_000


def test_old_format_results_still_report(tmp_path):
    """Files written before backend_record, vehicle and agreement_tol existed: every table, no guessed reference."""
    res = load_results([write_results(tmp_path / "in", old_format=True)])
    t = closed_loop_table(res).set_index("solver")
    assert t.loc["fastqp", "failed_steps"] == 1 and math.isnan(t.loc["fastqp", "speedup_vs_reference"])
    write_report(res, tmp_path / "o")
    md = (tmp_path / "o" / "README.md").read_text()
    assert "80.0 %" in md and "speed-up vs reference (median)" in md and "| reference |" not in md


def test_a_run_ended_by_a_guard_shows_its_status(tmp_path):
    import json

    src = write_results(tmp_path / "in")
    summary = src / "runs" / "synt-ws" / "fastqp" / "summary.json"
    summary.write_text(json.dumps({**json.loads(summary.read_text()), "run_status": "diverged"}))
    seal(summary.parent)
    write_report(load_results([src]), tmp_path / "o")
    md = (tmp_path / "o" / "README.md").read_text()
    assert "run status" in md and "| diverged |" in md
