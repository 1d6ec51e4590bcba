"""The study runner end to end: local pool and Dask give the same rows, a killed study resumes without loss or
duplicates, misbehaving backends give error / timeout / failed rows, and a row equals `mompc simulate` of its file."""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.study.store import read_trajectory
from problems.ocp import Guess
from solvers import Backend, backends, register
from solvers.options import Options
from solvers.result import SolveResult

ROOT = Path(__file__).resolve().parent.parent
COMPARED = ("status", "steps", "failed_steps", "rms_path_error", "final_path_error", "mean_surge_last_5s",
            "max_bound_violation", "convergence_time_s")


def _rows(folder: Path) -> pd.DataFrame:
    db = sqlite3.connect(folder / "study.sqlite")
    try:
        return pd.read_sql_query("SELECT * FROM runs", db).set_index("run_key").sort_index()
    finally:
        db.close()


def _same_results(a: pd.DataFrame, b: pd.DataFrame, tol: float) -> None:
    assert list(a.index) == list(b.index)
    for col in COMPARED:
        x, y = a[col], b[col]
        if not pd.api.types.is_numeric_dtype(x):
            assert list(x) == list(y), col
        else:
            assert np.allclose(x.to_numpy(float), y.to_numpy(float), rtol=0, atol=tol, equal_nan=True), col


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> Path:
    """The smoke set on the local pool with 2 workers, with its report."""
    out = tmp_path_factory.mktemp("smoke")
    assert main(["study", "--test-set", "smoke", "--workers", "2", "--out", str(out), "--no-progress"]) == 0
    return out


def test_smoke_set_on_the_local_pool(smoke, capsys):
    rows = _rows(smoke)
    assert len(rows) == 12 and set(rows["status"]) == {"ok"}
    assert set(rows["workers"]) == {2} and rows["worker"].nunique() == 2
    assert set(rows["family"]) == {"nominal", "lo", "initial", "current", "mismatch", "noise"}
    assert (rows["reproducible"] == 1).all()
    # the robustness families change the closed loop
    nominal = rows[(rows["family"] == "nominal") & (rows["solver"] == "ipopt")]["rms_path_error"].iloc[0]
    for fam in ("current", "mismatch", "noise"):
        assert rows[(rows["family"] == fam) & (rows["solver"] == "ipopt")]["rms_path_error"].iloc[0] != nominal
    for rel in rows["trajectory"]:
        assert len(read_trajectory(smoke, rel)) == 31
    html = (smoke / "index.html").read_text()
    assert "Recommendation per family" in html and "sqp-piqp-rti" in html and "data:image/png;base64" in html
    readme = (smoke / "README.md").read_text()
    assert "Performance profiles" in readme and (smoke / "figures" / "profiles.png").is_file()
    assert not list(smoke.rglob(".*.tmp"))
    # Re-running skips every finished run.
    before = rows["finished_at"]
    assert main(["study", "--test-set", "smoke", "--workers", "2", "--out", str(smoke), "--no-progress",
                 "--no-report"]) == 0
    assert "12 of 12 runs recorded (0 run now, 12 already in the store)" in capsys.readouterr().err
    assert (_rows(smoke)["finished_at"] == before).all()


@pytest.mark.parametrize("family", ["nominal", "current", "mismatch", "noise"])
def test_a_row_is_mompc_simulate_of_its_scenario_file(smoke, tmp_path, family):
    """The scenario file holds the run, the plant's current, mismatch and measurement noise included."""
    rows = _rows(smoke)
    row = rows[(rows["family"] == family) & (rows["solver"] == "ipopt")].iloc[0]
    assert row["reproducible"] == 1 and (family == "nominal") == pd.isna(row["plant"])
    out = tmp_path / "sim"
    assert main(["simulate", str(smoke / row["scenario_file"]), "--solver", "ipopt", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    if family != "nominal":
        assert json.loads((out / "run.json").read_text())["plant"] == json.loads(row["plant"])
    for col, key in (("rms_path_error", "rms_path_error_second_half"), ("final_path_error", "final_path_error"),
                     ("mean_surge_last_5s", "mean_surge_last_5s"), ("max_bound_violation", "max_constraint_violation"),
                     ("steps", "steps"), ("failed_steps", "failed_steps")):
        assert row[col] == pytest.approx(summary[key], rel=0, abs=1e-12), col
    sim = pd.read_csv(out / "trajectory.csv")
    mine = read_trajectory(smoke, row["trajectory"])
    for c in ("x", "y", "psi", "u", "v", "r", "s", "Fu", "Fv", "Fr", "vs"):
        assert np.allclose(sim[c], mine[c], rtol=0, atol=1e-12, equal_nan=True), c


def test_killed_study_resumes_without_loss_or_duplicates(smoke, tmp_path, capsys):
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "study", "--test-set", "smoke", "--workers", "2",
                             "--out", str(out), "--no-report", "--no-progress"], cwd=ROOT, env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 240
        n = 0
        while time.time() < deadline and proc.poll() is None:
            if (out / "study.sqlite").is_file():
                try:
                    n = len(_rows(out))
                except (sqlite3.Error, pd.errors.DatabaseError):
                    n = 0
                if n >= 4:
                    break
            time.sleep(0.2)
        assert proc.poll() is None and n >= 4, "the study ended (or never got going) before the kill"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the study and its workers, mid-way
        proc.wait()
    killed = _rows(out)
    assert 4 <= len(killed) < 12
    assert main(["study", "--test-set", "smoke", "--workers", "2", "--out", str(out), "--no-report",
                 "--no-progress"]) == 0
    assert f"({12 - len(killed)} run now, {len(killed)} already in the store)" in capsys.readouterr().err
    resumed = _rows(out)
    db = sqlite3.connect(out / "study.sqlite")
    assert db.execute("SELECT COUNT(*), COUNT(DISTINCT run_key) FROM runs").fetchone() == (12, 12)
    db.close()
    assert (resumed.loc[killed.index, "finished_at"] == killed["finished_at"]).all()  # not re-run
    _same_results(resumed, _rows(smoke), 1e-12)
    assert len(list((out / "trajectories").iterdir())) == 12  # no half-written file left


def test_fresh_starts_over(tmp_path, capsys):
    spec = tmp_path / "one.toml"
    spec.write_text('[study]\nsolvers = ["ipopt"]\nsteps = 3\n')
    argv = ["study", str(spec), "--out", str(tmp_path / "o"), "--workers", "0", "--no-report", "--no-progress"]
    assert main(argv) == 0 and main(argv) == 0
    assert "(0 run now, 1 already in the store)" in capsys.readouterr().err
    before = _rows(tmp_path / "o")["finished_at"].iloc[0]
    assert main(argv + ["--fresh"]) == 0
    assert "(1 run now, 0 already in the store)" in capsys.readouterr().err
    assert _rows(tmp_path / "o")["finished_at"].iloc[0] != before


class _Fake:
    def __init__(self, name: str, options: Options) -> None:
        self.name = name

    def solve(self, ocp, x0, P, scal, guess: Guess) -> SolveResult:
        if self.name == "fake-raise":
            raise RuntimeError("a bug in the backend")
        if self.name == "fake-hang":
            time.sleep(3600)
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        nan = np.full
        return SolveResult(self.name, "nan", False, nan((N + 1, nx), np.nan), nan((N, nu), np.nan),
                           nan(len(ocp.objectives), np.nan), float("nan"), 1, 1e-4, np.zeros((N + 1, nx)),
                           np.zeros((N, nu)), np.zeros((N + 1, nx)), np.array([]))


FAKES = ("fake-raise", "fake-hang", "fake-nan")


@pytest.fixture
def fakes():
    from solvers import registry

    for name in FAKES:
        if name not in backends():
            register(Backend(name=name, method="a misbehaving backend (a test)", options=Options, factory=_Fake,
                             default=False))
    yield
    for name in FAKES:  # other tests iterate over every registered backend
        registry._REGISTRY.pop(name, None)


def test_misbehaving_backends_give_error_timeout_and_failed_rows(fakes, tmp_path, capsys):
    spec = tmp_path / "fakes.toml"
    spec.write_text('[study]\nsolvers = ["fake-raise", "fake-hang", "fake-nan", "ipopt"]\nsteps = 4\n'
                    'time_limit_s = 2\n')
    started = time.time()
    rc = main(["study", str(spec), "--out", str(tmp_path / "o"), "--workers", "2", "--no-progress"])
    assert rc == 0 and time.time() - started < 60
    rows = _rows(tmp_path / "o").set_index("solver")
    assert rows.loc["fake-raise", "status"] == "error" and "a bug in the backend" in rows.loc["fake-raise", "message"]
    assert rows.loc["fake-hang", "status"] == "timeout" and pd.isna(rows.loc["fake-hang", "trajectory"])
    assert rows.loc["fake-nan", "status"] == "failed" and rows.loc["fake-nan", "failed_steps"] == 4
    assert rows.loc["ipopt", "status"] == "ok"
    err = capsys.readouterr().err
    assert "fake-hang: 1 timeout" in err and "fake-raise: 1 error" in err
    assert main(["study", str(spec), "--out", str(tmp_path / "o"), "--no-progress", "--no-report", "--strict"]) == 1
    html = (tmp_path / "o" / "index.html").read_text()
    assert "1 timeout" in html and "1 error" in html


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dask_cluster_gives_the_local_pools_rows(smoke, tmp_path):
    """A scheduler and one worker on loopback, started here and stopped at the end."""
    port = _free_port()
    dask = str(Path(sys.executable).with_name("dask"))
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([dask, "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1", "--nworkers", "1",
                                       "--host", "127.0.0.1", "--no-dashboard"], cwd=tmp_path, env=_env(),
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        out = tmp_path / "dask"
        run = subprocess.run([sys.executable, "-m", "bench.cli", "study", "--test-set", "smoke", "--dask",
                              f"tcp://127.0.0.1:{port}", "--out", str(out), "--no-report", "--no-progress"],
                             cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-3000:]
        rows = _rows(out)
        assert set(rows["engine"]) == {"dask"} and set(rows["workers"]) == {1}
        _same_results(rows, _rows(smoke), 1e-9)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
