"""reports.pareto on a synthetic Pareto CSV (no solver needed): typed reading and the figure."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from reports.pareto import load_pareto, plot_pareto
from reports.read import ResultFileError

COLUMNS = ("trace", "scenario", "solver", "horizon", "epsilon", "nu", "alpha", "J1", "J2", "success", "status",
           "dist", "J2_lo_at_J1", "front_gap")


def write_front(path, success=None):
    rows = []
    for k, eps in enumerate((0.0, 1.0, 10.0, 100.0)):
        nu = 10.0 / (1 + eps)
        rows.append(dict(trace="lo", scenario="s", solver="x", horizon=5, epsilon=eps, nu=nu, alpha=nu / (1 + nu),
                         J1=1 + eps, J2=10 / (1 + eps), success=True, status="ok", dist=0.0))
    for a in (0.0, 0.5, 1.0):
        rows.append(dict(trace="ws", scenario="s", solver="x", horizon=5, alpha=a, J1=1 + 10 * (1 - a), J2=1 + 9 * a,
                         success=a != 0.5, status="ok" if a != 0.5 else "failed", dist=0.1, J2_lo_at_J1=1.0,
                         front_gap=1e-9))
    df = pd.DataFrame(rows, columns=COLUMNS)
    if success is not None:
        df["success"] = df["success"].astype(object)
        df.loc[0, "success"] = success
    df.to_csv(path, index=False)
    return path


def test_load_pareto_types(tmp_path):
    df = load_pareto(write_front(tmp_path / "pareto.csv"))
    assert tuple(df.columns) == COLUMNS and len(df) == 7
    assert df["success"].dtype == bool and df["success"].sum() == 6
    assert pd.isna(df.loc[df.trace == "lo", "front_gap"]).all() and np.isnan(df.loc[4, "epsilon"])
    assert df["horizon"].dtype == "Int64"
    png = plot_pareto(tmp_path / "pareto.csv", tmp_path / "fig" / "pareto.png")
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize("bad, what", [("", "empty"), ("maybe", "not a boolean")])
def test_bad_success_cell(tmp_path, bad, what):
    f = write_front(tmp_path / "pareto.csv", success=bad)
    with pytest.raises(ResultFileError, match=f"pareto.csv: success: line 2: .*{what}"):
        load_pareto(f)
