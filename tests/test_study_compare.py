"""`mompc compare` is a study: one store, resume by run key, a reused --out never mixes comparisons, the headline
starts with the same-answer verdict, and every configuration it shows is accepted as input."""

from __future__ import annotations

import json
import sqlite3

from bench.cli import main
from solvers import available_labels


def test_compare_is_a_resumable_study_and_a_reused_out_does_not_mix(tmp_path, capsys):
    out = tmp_path / "cmp"
    base = ["compare", "--out", str(out), "--scenarios", "paper-ws", "--steps", "5", "--no-scaling", "--repeats", "2",
            "--no-progress"]
    assert main(base + ["--solvers", "ipopt,sqp-piqp-rti"]) == 0
    captured = capsys.readouterr()
    headline = json.loads(captured.out)
    assert headline["verdict"][0].startswith("paper-ws: ") and "follow the reference closed loop" in headline["verdict"][0]
    shown = {r["solver"] for r in headline["same_answer"]}
    assert shown == {"ipopt", "sqp-piqp-rti"} and shown <= set(available_labels())
    ipopt = next(r for r in headline["same_answer"] if r["solver"] == "ipopt")
    assert ipopt["reference"] and ipopt["same_answer"] and ipopt["distance_m"] == 0 and ipopt["repeats"] == 2
    db = sqlite3.connect(out / "study" / "study.sqlite")
    assert db.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 4  # 2 configurations × 2 repeats
    db.close()
    run = json.loads((out / "results" / "runs" / "paper-ws" / "ipopt" / "run.json").read_text())
    assert run["backend_record"]["reference"] and run["backend_record"]["options"]["tol"] == 1e-10
    assert "comparison/index.html" in (out / "index.html").read_text()
    assert (out / "comparison" / "index.html").is_file()

    # The same DIR, fewer configurations: nothing re-run, nothing of the first comparison shown.
    assert main(base + ["--solvers", "ipopt"]) == 0
    captured = capsys.readouterr()
    assert "(0 run now, 2 already in the store)" in captured.err
    assert {r["solver"] for r in json.loads(captured.out)["same_answer"]} == {"ipopt"}
    assert sorted(p.name for p in (out / "results" / "runs" / "paper-ws").iterdir()) == ["ipopt"]
    assert "sqp-piqp-rti" not in (out / "README.md").read_text()
    assert not [f for f in out.rglob("*") if f.is_file() and f.stat().st_size == 0]


def test_the_default_comparison_includes_the_slow_backends_for_their_stated_steps():
    """A backend with compare_steps (python-control) is compared by default: that many steps, timed once."""
    from collections import Counter

    from bench.compare import compare_runs, default_configs
    from solvers import configurations

    import pytest

    configs = default_configs()
    slow = [c for c in configs if c.backend.compare_steps]
    if not slow:
        pytest.skip("no backend with compare_steps is available here")
    assert all(not c.backend.default for c in slow)
    fast = next(c.label for c in configs if not c.backend.compare_steps)
    assert [c.label for c in configs if not c.backend.compare_steps] == [c.label for c in configurations()]
    runs = compare_runs(("paper-ws",), configs, steps=None, repeats=3)
    per_label = Counter(r.label for r in runs)
    for c in slow:
        assert per_label[c.label] == 1
        assert all(r.steps == c.backend.compare_steps for r in runs if r.label == c.label)
    assert per_label[fast] == 3
