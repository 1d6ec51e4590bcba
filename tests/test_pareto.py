"""Remark 2: the LO sweep over ε and the WS sweep over α lie on one Pareto front (IPOPT, N = 5)."""

from functools import lru_cache

import numpy as np
import pandas as pd
import pytest

from bench.pareto import COLUMNS, pareto_study, polyline_distance, write_pareto_csv
from reports.pareto import load_pareto, plot_pareto
from solvers import make_solver
from tests.helpers import problem_for

# Measured at N = 5 with 9 points a trace: interior front gaps ≤ 4e-10 (paper-ws, circle-ws).
FRONT_GAP_TOL = 1e-6


@lru_cache(maxsize=None)
def study(name: str):
    return pareto_study(problem_for(name, horizon=5), make_solver("ipopt", {"tol": 1e-10}), n_lo=9, n_ws=9)


@pytest.mark.parametrize("name", ["paper-ws", "circle-ws"])
def test_ws_points_lie_on_the_lo_front(name):
    rows, summary = study(name)
    assert summary["failed_lo"] == 0 and summary["failed_ws"] == 0
    ws = [r for r in rows if r["trace"] == "ws"]
    # α = 1 only minimises J1 (its J2 is that of any near-minimiser): weakly Pareto, left out.
    gaps = np.array([r["front_gap"] for r in ws if r["alpha"] < 1])
    assert np.all(np.abs(gaps) <= FRONT_GAP_TOL), gaps


@pytest.mark.parametrize("name", ["paper-ws", "circle-ws"])
def test_lo_map_eps_nu_alpha(name):
    rows, _ = study(name)
    lo = [r for r in rows if r["trace"] == "lo"]
    nu = np.array([r["nu"] for r in lo])
    J1 = np.array([r["J1"] for r in lo])
    # ν = −dJ2/dJ1 along a convex front: non-increasing in ε, zero once J1 ≤ δ is slack.
    assert np.all(np.diff(nu) <= 1e-9 * np.abs(nu[:-1]) + 1e-12), nu
    assert nu[-1] == pytest.approx(0.0, abs=1e-8)
    assert np.all(np.diff(J1) >= -1e-9 * J1[:-1])
    # Its slack end is the WS point at α = 0 (Case 2).
    ws0 = next(r for r in rows if r["trace"] == "ws" and r["alpha"] == 0.0)
    assert ws0["J1"] == pytest.approx(lo[-1]["J1"], rel=1e-6) and ws0["J2"] == pytest.approx(lo[-1]["J2"], rel=1e-6)
    assert ws0["dist"] <= 1e-6


def test_polyline_distance():
    line = np.array([[0.0, 1.0], [1.0, 0.0]])
    d = polyline_distance(np.array([[0.0, 0.0], [2.0, 0.0], [0.5, 0.5]]), line)
    assert d == pytest.approx([np.sqrt(0.5), 1.0, 0.0])


def test_result_file_and_figure(tmp_path):
    rows, _ = study("paper-ws")
    csv = tmp_path / "pareto.csv"
    write_pareto_csv(rows, csv)
    df = load_pareto(csv)
    assert tuple(df.columns) == COLUMNS and len(df) == len(rows)
    assert df["success"].dtype == bool and df["success"].all()
    np.testing.assert_allclose(df["J2"], [r["J2"] for r in rows], rtol=0, atol=0)
    assert pd.isna(df.loc[df.trace == "lo", "front_gap"]).all()
    png = plot_pareto(csv, tmp_path / "pareto.png")
    assert png.stat().st_size > 10_000
