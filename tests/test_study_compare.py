"""`mompc compare` is a study: one store, resume by run key, a reused --out never mixes comparisons, the headline
starts with the same-answer verdict, and every configuration it shows is accepted as input."""

from __future__ import annotations

import json
import re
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


class _Slow:
    """A configuration whose solver spends ``build_s`` once (its first solve) and ``step_s`` on every solve."""

    def __init__(self, label: str, build_s: float, step_s: float) -> None:
        self.label, self.solver, self.build_s, self.step_s = label, "ipopt", build_s, step_s

    def make(self):
        import time

        from solvers import make_solver

        inner, cfg = make_solver("ipopt"), self

        class Solver:
            name = "ipopt"

            def __init__(self) -> None:
                self.first = True

            def solve(self, *args):
                extra = cfg.step_s + (cfg.build_s if self.first else 0.0)
                self.first = False
                time.sleep(extra)
                result = inner.solve(*args)
                result.solve_time_s += extra
                return result

        return Solver()


def test_the_scaling_budget_projects_building_apart_from_solving():
    """Two seconds of building (acados' code generation) do not stop a fast solver at the next N; slow solves do."""
    from bench.studies import scaling_study
    from problems.build import build_problem
    from problems.scenario import load_builtin

    pb = build_problem(load_builtin("paper-ws"))
    configs = [_Slow("builds-slowly", 2.0, 0.0), _Slow("solves-slowly", 0.0, 1.0)]
    rows = scaling_study(pb, configs, horizons=(5, 10), steps=3, warmup=1, budget_s=10.0)
    at10 = {r["solver"]: r for r in rows if r["horizon"] == 10}
    assert at10["builds-slowly"]["status"] == "" and at10["builds-slowly"]["steps"] == 2
    # The two warm steps sleep 2 s between them; IPOPT's own time on top depends on the machine's load.
    status = at10["solves-slowly"]["status"]
    warm = re.match(r"not run: ([0-9.]+) s of warm steps", status)
    assert warm and 2.0 <= float(warm.group(1)) < 4.0 and status.endswith("over the 10 s budget"), status
