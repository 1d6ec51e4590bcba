"""bench.metrics against hand-made trajectories with known answers, and log vs result files."""

import math

import numpy as np
import pandas as pd
import pytest

from bench import metrics
from bench.closed_loop import run_closed_loop, write_run
from bench.metrics import metrics_from_files, metrics_from_table, settling_time
from solvers import make_solver
from tests.helpers import problem_for

DT = 0.01
T = 10.0
META = {"u_ref": 1.0, "force_max": [500.0, 500.0, 500.0], "vs_min": 0.0, "vs_max": 2.0,
        "switches": {"path_dynamics": "first-order"}, "path": {"type": "line", "origin": [0.0, 0.0], "heading": 0.0}}


def straight_run(error, surge=lambda t: np.ones_like(t)) -> pd.DataFrame:
    """Along p(s) = (s, 0) at s = t, offset sideways by error(t); Fu = 100 N, v_s = 1."""
    t = np.round(np.arange(0.0, T + DT / 2, DT), 12)
    n = len(t)
    df = pd.DataFrame({
        "t": t, "x": t, "y": error(t), "psi": 0.0, "u": surge(t), "v": 0.0, "r": 0.0, "s": t,
        "Fu": 100.0, "Fv": 0.0, "Fr": 0.0, "vs": 1.0, "J1": np.linspace(10, 1, n), "J2": 5.0,
        "solve_time_s": 0.002, "status": "ok", "success": True, "iterations": 3.0,
    })
    last = n - 1  # the last row is a state only
    df.loc[last, ["Fu", "Fv", "Fr", "vs", "J1", "J2", "solve_time_s", "iterations"]] = np.nan
    df["success"] = df["success"].astype(object)
    df.loc[last, ["status", "success"]] = [None, None]
    return df


def test_exponentially_decaying_error():
    e0, tau = 1.0, 1.0
    m = metrics_from_table(straight_run(lambda t: e0 * np.exp(-t / tau)), META)
    # e0 e^{−t/τ} < 0.05 for t > τ ln(e0/0.05): the first grid time after it.
    t_star = tau * math.log(e0 / metrics.CONVERGED_M)
    assert m["convergence_time_s"] == pytest.approx(math.ceil(t_star / DT) * DT)
    # ∫_0^T e0 e^{−t/τ} dt; the trapezoidal rule is within dt²/12τ² of it (relative).
    assert m["integrated_path_error"] == pytest.approx(e0 * tau * (1 - math.exp(-T / tau)), rel=1e-5)
    assert m["final_path_error"] == pytest.approx(e0 * math.exp(-T / tau))
    assert m["max_path_error_after_transient"] == pytest.approx(e0 * math.exp(-m["convergence_time_s"] / tau))
    assert m["steps"] == 1000 and m["failed_steps"] == 0 and m["failed_fraction"] == 0.0
    # Fu = 100 N held for T seconds: ∫ ‖F‖² dt = 100² T.
    assert m["control_effort"] == pytest.approx(100.0 ** 2 * T)
    assert m["max_abs_force"] == 100.0 and m["min_vs"] == 1.0
    assert m["max_constraint_violation"] == 0.0 and m["inputs_within_bounds"]
    assert m["J1_first"] == 10.0 and m["J1_final"] == pytest.approx(1 + 9 / 1000) and m["J2_max"] == 5.0
    assert m["J1_star_final"] is None and m["J1_star_increases"] is None  # a WS run has no J1*
    assert m["median_solve_time_s"] == pytest.approx(0.002) and m["total_solve_time_s"] == pytest.approx(2.0)
    assert m["max_iterations"] == 3.0


def test_step_error_and_surge():
    """Error 1 m until t = 2 s, then 3 cm; surge u_r + 0.5 e^{−t}."""
    df = straight_run(lambda t: np.where(t < 2.0, 1.0, 0.03), surge=lambda t: 1.0 + 0.5 * np.exp(-t))
    m = metrics_from_table(df, META)
    assert m["convergence_time_s"] == pytest.approx(2.0)
    assert m["rms_path_error_after_transient"] == pytest.approx(0.03)
    # 1 m for 2 s, 3 cm for 8 s, and half a step across the jump.
    assert m["integrated_path_error"] == pytest.approx(2.0 + 0.03 * 8.0 - 0.5 * DT * (1 - 0.03))
    t = df["t"].to_numpy()
    after = t >= 2.0
    assert m["rms_surge_error_after_transient"] == pytest.approx(np.sqrt(np.mean((0.5 * np.exp(-t[after])) ** 2)))
    assert m["max_abs_surge_error_after_transient"] == pytest.approx(0.5 * math.exp(-2.0))
    assert m["surge_settling_time_s"] == pytest.approx(math.ceil(math.log(10) / DT) * DT)
    assert m["mean_surge_last_5s"] == pytest.approx(np.mean(1.0 + 0.5 * np.exp(-t[t >= 5.0])))


def test_never_converges_and_bad_steps():
    df = straight_run(lambda t: 0.01 + 0.1 * t)  # leaves the path
    df.loc[3, "Fu"] = 510.0  # 10 N over the 500 N bound: 0.02 relative
    df.loc[4, "vs"] = -0.5  # 0.5 below v_s ≥ 0: relative to max(1, 0)
    df.loc[[5, 6], "success"] = False
    df.loc[[5, 6], ["J1", "J2"]] = np.nan
    df["J1_star"] = np.nan
    df.loc[: len(df) - 2, "J1_star"] = 10.0
    df.loc[7, "J1_star"] = 11.0  # one increase of 10 %
    m = metrics_from_table(df, META)
    assert m["convergence_time_s"] is None
    assert m["rms_path_error_after_transient"] is None and m["rms_surge_error_after_transient"] is None
    assert m["max_constraint_violation"] == pytest.approx(0.5) and not m["inputs_within_bounds"]
    assert m["min_vs"] == -0.5 and m["max_abs_force"] == 510.0
    assert m["failed_steps"] == 2 and m["failed_fraction"] == pytest.approx(2 / 1000)
    assert m["J1_star_increases"] == 1 and m["J1_star_largest_increase"] == pytest.approx(0.1)


def test_csv_round_trip_and_second_order_speed(tmp_path):
    df = straight_run(lambda t: np.exp(-t))
    df["sdot"] = 0.7
    df.to_csv(tmp_path / "trajectory.csv", index=False)  # success becomes "True"/"False"/""
    back = pd.read_csv(tmp_path / "trajectory.csv")
    assert metrics_from_table(back, META) == metrics_from_table(df, META)
    second = {**META, "switches": {"path_dynamics": "second-order"}}
    assert metrics_from_table(back, second)["min_vs"] == 0.7  # the state ṡ under (39)


def test_log_and_result_files_agree(tmp_path):
    """log.metrics() and the metrics from the written files alone are the same numbers."""
    pb = problem_for("paper-lo")
    log = run_closed_loop(pb, make_solver("ipopt"), steps=15)
    summary = log.metrics()
    write_run(log, tmp_path)
    assert metrics_from_files(tmp_path) == summary
    assert summary["convergence_time_s"] == settling_time(log.column("t"), log.path_errors(), metrics.CONVERGED_M)
    assert summary["integrated_path_error"] == pytest.approx(metrics.trapezoid(log.column("t"), log.path_errors()))
    assert summary["J1_star_final"] == pytest.approx(log.rows[-2]["J1_star"])
    for key in ("steps", "failed_steps", "final_path_error", "rms_path_error_second_half", "mean_surge_last_5s",
                "max_abs_force", "min_vs", "median_solve_time_s", "p95_solve_time_s", "max_solve_time_s"):
        assert key in summary  # the summary.json fields of docs/formats.md
