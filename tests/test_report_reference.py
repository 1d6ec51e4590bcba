"""The reference backend and the agreement tolerances come from the result files, never from a name."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from reports.comparison import benchmark_table, closed_loop_table, load_results, solve_table, write_report
from reports.comparison.notes import number, tolerance_sentence
from tests.report_fixtures import seal, write_results

REPORTS = Path(__file__).resolve().parents[1] / "reports"


def make_reference(src: Path, solver: str) -> None:
    """Mark ``solver``'s runs and benchmarks as the reference, every other one as not."""
    for run_json in src.rglob("run.json"):
        meta = json.loads(run_json.read_text())
        meta["backend_record"]["reference"] = meta["backend_record"]["name"] == solver
        run_json.write_text(json.dumps(meta))
        seal(run_json.parent)
    bench = json.loads((src / "bench.json").read_text())
    for b in bench["benchmarks"]:
        b["extra_info"]["reference"] = b["params"]["config"] == solver
    (src / "bench.json").write_text(json.dumps(bench))


def test_the_reference_is_the_run_whose_record_says_so(tmp_path):
    src = write_results(tmp_path / "in")
    make_reference(src, "fastqp")
    res = load_results([src])
    t = closed_loop_table(res).set_index("solver")
    assert t.loc["fastqp", "speedup_vs_reference"] == 1.0 and t.loc["ipopt", "speedup_vs_reference"] == 0.5
    b = benchmark_table(res.benchmarks).set_index("solver")
    assert b.loc["fastqp", "speedup_vs_reference"] == 1.0 and b.loc["ipopt", "speedup_vs_reference"] == pytest.approx(0.2)
    write_report(res, tmp_path / "o")
    md = (tmp_path / "o" / "README.md").read_text()
    page = (tmp_path / "o" / "index.html").read_text()
    assert "speed-up vs fastqp (median)" in md and "speed-up vs fastqp (median)" in page
    assert "speed-up vs ipopt" not in md
    assert "the median of the reference backend (fastqp)" in md


def test_old_run_files_say_the_reference_is_unknown(tmp_path):
    res = load_results([write_results(tmp_path / "in", old_format=True)])
    t = closed_loop_table(res)
    assert t["speedup_vs_reference"].isna().all() and t["reference"].isna().all()
    assert benchmark_table(res.benchmarks)["speedup_vs_reference"].isna().all()
    write_report(res, tmp_path / "o")
    md = (tmp_path / "o" / "README.md").read_text()
    assert "has no backend_record, so which run is the reference is not recorded" in md
    assert "mark no benchmark as the reference" in md
    assert "the reference backend (not named by these files)" in md
    assert "agreement tolerance" not in md and "do not record" in md


def test_tolerance_sentence_comes_from_agreement_tol(tmp_path):
    res = load_results([write_results(tmp_path / "in")])
    text = tolerance_sentence(res.solves, res.runs)
    assert "1e-6 for ipopt" in text
    assert "1e-4 for fastqp (approximate by design: first-order QP iterations (test))" in text
    assert solve_table(res).set_index("solver")["agreement_tol"].to_dict() == {"ipopt": 1e-6, "fastqp": 1e-4}
    solves = res.solves.assign(agreement_tol=[2.5e-3] * len(res.solves))
    assert "2.5e-3 for ipopt and fastqp" in tolerance_sentence(solves, [])
    write_report(res, tmp_path / "o")
    assert "1e-6 for ipopt; 1e-4 for fastqp" in (tmp_path / "o" / "README.md").read_text()


def test_number_as_written():
    assert [number(x) for x in (1e-6, 1e-3, 2.5e-4, 0.05, 10.0, 0.0)] == ["1e-6", "1e-3", "2.5e-4", "0.05", "10", "0"]
    assert number(math.inf) == "inf"


def test_reports_never_name_a_backend():
    hits = [f"{p.relative_to(REPORTS)}:{i}" for p in REPORTS.rglob("*") if p.suffix in (".py", ".j2")
            for i, line in enumerate(p.read_text().splitlines(), 1) if "ipopt" in line.lower()]
    assert not hits, hits


@pytest.mark.parametrize("module", ["reports.comparison", "reports.reproduction", "reports.read"])
def test_no_project_imports(module):
    import subprocess
    import sys
    code = (f"import sys, {module}; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('problems', 'solvers', 'bench')); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], cwd=REPORTS.parent, check=True)
