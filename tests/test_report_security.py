"""Names from result files never steer where the reports write."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd
import pytest

from bench.cli import main
from reports.outpaths import OutDir, slug
from reports.read import ResultFileError

ESCAPE = "x/../../../../../../tmp/escape_test"


def _snapshot() -> dict[str, float]:
    return {str(p): p.stat().st_mtime for p in Path("/tmp").glob("escape_test*")}


def test_scaling_scenario_cannot_escape_the_output_directory(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    pd.DataFrame([{"scenario": ESCAPE, "solver": s, "horizon": n, "median_step_s": 1e-3 * n}
                  for s in ("a", "b") for n in (10, 20)]).to_csv(src / "scaling.csv", index=False)
    out = tmp_path / "a" / "b" / "c" / "out"
    before = _snapshot()
    assert main(["report", str(src), "--out", str(out)]) == 0
    assert _snapshot() == before  # nothing new or rewritten outside --out
    written = [p for p in tmp_path.rglob("*") if p.is_file() and src not in p.parents]
    assert written and all(out.resolve() in p.resolve().parents for p in written)
    figures = sorted(p.name for p in (out / "figures").iterdir())
    assert figures == ["scaling_x_.._.._.._.._.._.._tmp_escape_test.png"]
    assert f"figures/{figures[0]}" in (out / "README.md").read_text()


def test_slug():
    assert slug("paper-ws") == "paper-ws" and slug("ws-paper-beta0.1") == "ws-paper-beta0.1"
    assert slug(ESCAPE) == "x_.._.._.._.._.._.._tmp_escape_test"
    assert "/" not in slug("a/b\\c") and slug("..") == "x" and slug("") == "x" and slug(".hidden") == "hidden"
    assert len(slug("y" * 500)) == 80


def test_out_dir_refuses_paths_outside(tmp_path):
    out = OutDir(tmp_path / "o")
    assert out.path("figures", "a.png") == (tmp_path / "o" / "figures" / "a.png").resolve()
    with pytest.raises(ResultFileError, match="output path: lies outside the output directory"):
        out.path("figures", "../../escape.png")
    with pytest.raises(ResultFileError):
        out.path("/etc/passwd")
    (tmp_path / "o").mkdir()
    os.symlink(tmp_path, tmp_path / "o" / "link")
    with pytest.raises(ResultFileError):
        out.path("link", "escape.png")


def test_distinct_names_get_distinct_slugs(tmp_path):
    out = OutDir(tmp_path)
    assert out.slug("a/b") == "a_b" and out.slug("a?b") == "a_b-2" and out.slug("a/b") == "a_b"


def test_names_in_the_page_are_escaped(tmp_path):
    import json

    from reports.comparison import load_results, write_report
    from tests.report_fixtures import seal, write_results

    src = write_results(tmp_path / "in")
    evil = '<script>alert("x")</script>'
    for run_json in src.rglob("run.json"):
        meta = json.loads(run_json.read_text())
        meta["scenario"] = evil
        run_json.write_text(json.dumps(meta))
        seal(run_json.parent)
    write_report(load_results([src]), tmp_path / "o")
    page = (tmp_path / "o" / "index.html").read_text()
    assert "<script>" not in page and "&lt;script&gt;" in page
    assert all(p.parent == tmp_path / "o" / "figures" for p in (tmp_path / "o" / "figures").rglob("*"))
