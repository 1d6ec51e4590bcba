"""Tests for reports.figures on small synthetic run directories (an LO run and a WS run)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from tests.report_fixtures import seal

from reports.figures import (
    Run,
    load_run,
    plot_inputs,
    plot_paths,
    plot_solve_times,
    plot_surge,
    plot_value_functions,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
COLUMNS = [
    "t", "x", "y", "psi", "u", "v", "r", "s", "Fu", "Fv", "Fr", "vs", "alpha", "nu",
    "J1", "J2", "J1_star", "delta", "solve_time_s", "status", "success",
]


def make_run_dir(root: Path, name: str, formulation: str, steps: int = 12, failed: int = 5,
                 vs_bounds: tuple[float, float] = (0.0, 2.0)) -> Path:
    """Write a synthetic run directory with ``steps`` control steps, one of them failed."""
    d = root / name
    d.mkdir()
    rng = np.random.default_rng(len(name))
    dt = 0.5
    t = dt * np.arange(steps + 1)
    s = 0.9 * t
    rows = {
        "t": t, "x": s, "y": np.sin(0.5 * s) + 0.3 * np.exp(-t), "psi": np.zeros_like(t),
        "u": 1.0 - 0.8 * np.exp(-t), "v": np.zeros_like(t), "r": np.zeros_like(t), "s": s,
        "Fu": 40 * np.exp(-t) + 5, "Fv": 2 * np.sin(t), "Fr": np.cos(t), "vs": 0.5 + 0.4 * (1 - np.exp(-t)),
        "alpha": np.full_like(t, 0.3) if formulation == "ws" else np.full_like(t, np.nan),
        "nu": np.full_like(t, 0.1) if formulation == "lo" else np.full_like(t, np.nan),
        "J1": 10 * np.exp(-t) + 1e-3, "J2": 5 * np.exp(-0.5 * t) + 0.1,
        "J1_star": 9 * np.exp(-t) + 1e-3 if formulation == "lo" else np.full_like(t, np.nan),
        "delta": np.full_like(t, 0.01) if formulation == "lo" else np.full_like(t, np.nan),
        "solve_time_s": rng.uniform(0.005, 0.05, t.size),
    }
    df = pd.DataFrame(rows)
    df["status"] = "Solve_Succeeded"
    df["success"] = "True"
    df.loc[failed, ["status", "success"]] = ["Maximum_Iterations_Exceeded", "False"]
    last = df.index[-1]
    solver_cols = ["Fu", "Fv", "Fr", "vs", "alpha", "nu", "J1", "J2", "J1_star", "delta", "solve_time_s"]
    df[solver_cols + ["status", "success"]] = df[solver_cols + ["status", "success"]].astype(object)
    df.loc[last, solver_cols + ["status", "success"]] = None
    df[COLUMNS].to_csv(d / "trajectory.csv", index=False)

    sp = np.linspace(-0.5, s[-1] + 1.0, 200)
    pd.DataFrame({"s": sp, "x": sp, "y": np.sin(0.5 * sp)}).to_csv(d / "path.csv", index=False)
    meta = {
        "label": f"{formulation.upper()} {name}", "formulation": formulation, "conventions": "paper",
        "beta": 0.5 if formulation == "ws" else None, "u_ref": 1.0, "force_max": [50.0, 10.0, 5.0],
        "vs_min": vs_bounds[0], "vs_max": vs_bounds[1], "solver": "ipopt", "scenario": "synthetic",
    }
    (d / "run.json").write_text(json.dumps(meta))
    (d / "summary.json").write_text(json.dumps({"mean_solve_time_s": 0.02}))
    return seal(d)


@pytest.fixture
def runs(tmp_path: Path) -> list[Run]:
    lo = make_run_dir(tmp_path, "lo_run", "lo", failed=5)
    ws = make_run_dir(tmp_path, "ws_run", "ws", failed=7, vs_bounds=(-100.0, 100.0))
    return [load_run(lo), load_run(ws)]


def assert_png(path: Path) -> None:
    assert path.is_file(), path
    data = path.read_bytes()
    assert data.startswith(PNG_SIGNATURE)
    assert len(data) > 5000


def test_load_run_parses_cells(runs: list[Run]) -> None:
    lo, ws = runs
    assert lo.label == "LO lo_run"
    assert lo.meta["formulation"] == "lo"
    assert lo.failed.sum() == 1 and lo.failed[5]
    assert ws.failed.sum() == 1 and ws.failed[7]
    assert lo.traj["success"].iloc[-1] is pd.NA  # empty cell on the last row (nullable "boolean")
    assert np.isnan(lo.traj["Fu"].iloc[-1])
    assert ws.traj["J1_star"].isna().all()
    assert list(lo.path.columns) == ["s", "x", "y"]


def test_every_figure_is_a_png(runs: list[Run], tmp_path: Path) -> None:
    out = tmp_path / "figs"
    plot_paths(runs, out / "paths.png", "Paths")
    plot_surge(runs, out / "surge.png", "Surge")
    for run in runs:
        plot_inputs(run, out / f"inputs_{run.meta['formulation']}.png", f"Inputs {run.label}")
        plot_value_functions(run, out / f"values_{run.meta['formulation']}.png", f"Values {run.label}")
    plot_solve_times(runs, out / "times.png", "Solve times")
    names = ["paths", "surge", "inputs_lo", "inputs_ws", "values_lo", "values_ws", "times"]
    for name in names:
        assert_png(out / f"{name}.png")
    assert plt.get_fignums() == []


def test_all_nan_columns_do_not_break(runs: list[Run], tmp_path: Path) -> None:
    run = runs[1]
    run.traj[["J1", "J2", "solve_time_s"]] = np.nan
    plot_value_functions(run, tmp_path / "v.png", "all empty")
    plot_solve_times([run], tmp_path / "t.png", "all empty")
    assert_png(tmp_path / "v.png")
    assert_png(tmp_path / "t.png")
    assert plt.get_fignums() == []


def test_missing_column_raises(tmp_path: Path) -> None:
    d = make_run_dir(tmp_path, "bad", "ws")
    df = pd.read_csv(d / "trajectory.csv").drop(columns=["solve_time_s"])
    df.to_csv(d / "trajectory.csv", index=False)
    with pytest.raises(ValueError, match="solve_time_s"):
        load_run(d)


def test_missing_path_file_raises(tmp_path: Path) -> None:
    d = make_run_dir(tmp_path, "nopath", "lo")
    (d / "path.csv").unlink()
    with pytest.raises(ValueError, match="path.csv"):
        load_run(d)


def test_missing_run_json_key_raises(tmp_path: Path) -> None:
    d = make_run_dir(tmp_path, "nometa", "lo")
    meta = json.loads((d / "run.json").read_text())
    del meta["force_max"]
    (d / "run.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="force_max"):
        load_run(d)


def test_no_project_imports() -> None:
    code = (
        "import sys, reports.figures; "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('problems', 'solvers', 'bench')); "
        "assert not bad, bad"
    )
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], cwd=root, check=True)


def _captured(monkeypatch: pytest.MonkeyPatch) -> list:
    """Figures handed to reports.figures._save, kept open for inspection (closed by the caller)."""
    import reports.figures as figures

    figs: list = []
    monkeypatch.setattr(figures, "_save", lambda fig, out: figs.append(fig))
    return figs


def _crosses(ax) -> int:
    return sum(len(l.get_xdata()) for l in ax.get_lines() if l.get_marker() == "x" and l.get_color() == "red")


def _bounds(ax) -> list[float]:
    return sorted(l.get_ydata()[0] for l in ax.get_lines() if l.get_linestyle() == "--" and l.get_color() == "k")


@pytest.mark.parametrize("many", [False, True])
def test_one_inputs_figure_for_one_run_or_many(runs: list[Run], tmp_path: Path, monkeypatch, many: bool) -> None:
    figs = _captured(monkeypatch)
    plot_inputs(runs if many else runs[0], tmp_path / "i.png", "inputs")
    (fig,) = figs
    try:
        axes = fig.axes
        assert len(axes) == 4
        for ax in axes:  # one failed step per run, on every panel
            assert _crosses(ax) == (2 if many else 1)
        assert _bounds(axes[0]) == [-50.0, 50.0] and _bounds(axes[2]) == [-5.0, 5.0]
        assert _bounds(axes[3]) == [0.0, 2.0]  # the ws run's ±100 are off scale, stated, not drawn
        if many:
            assert "100" in axes[3].get_title(loc="right")
        labels = axes[0].get_legend().get_texts()
        assert [t.get_text() for t in labels][-1] == "failed step"
        assert [t.get_text() for t in labels].count("failed step") == 1
        if many:
            assert {r.label for r in runs} <= {t.get_text() for t in labels}
    finally:
        plt.close("all")


@pytest.mark.parametrize("many", [False, True])
def test_one_values_figure_for_one_run_or_many(runs: list[Run], tmp_path: Path, monkeypatch, many: bool) -> None:
    figs = _captured(monkeypatch)
    plot_value_functions(runs if many else runs[0], tmp_path / "v.png", "values")
    (fig,) = figs
    try:
        top, bottom = fig.axes
        assert top.get_yscale() == bottom.get_yscale() == "log"
        assert _crosses(top) == _crosses(bottom) == (2 if many else 1)
        assert "J_1^*" in top.get_ylabel()  # the LO run has J1*
        drawn = [l for l in top.get_lines() if l.get_marker() != "x"]
        assert len(drawn) == (2 if many else 1)
    finally:
        plt.close("all")


def test_overlay_pngs(runs: list[Run], tmp_path: Path) -> None:
    plot_inputs(runs, tmp_path / "inputs.png", "Inputs, overlaid")
    plot_value_functions(runs, tmp_path / "values.png", "Values, overlaid")
    assert_png(tmp_path / "inputs.png")
    assert_png(tmp_path / "values.png")
    assert plt.get_fignums() == []


def test_lines_beyond_the_colours_stay_apart():
    """The comparison's scaling figure has 14 solvers against 9 colours: colour, marker and line style never repeat."""
    from reports.figures import _color, _marker_line

    styles = [(_color(i), *_marker_line(i)) for i in range(36)]
    assert len(set(styles)) == len(styles)
