"""The acados backends (acados-sqp, acados-rti): install, availability, agreement with IPOPT, closed loops.

The whole module runs against a fresh cache folder (MOMPC_CACHE_DIR), so the first test
installs the pinned wheel there from the registry (solvers/acados/install.py) and the solvers
are generated and compiled there. Where that is impossible (no registry, another platform,
no compiler) the tests that need acados skip with the backend's own ``unavailable:`` reason.
The coexistence of acados' HPIPM with CasADi's hpipm plugin in one process (the reason this
backend once needed a process of its own) runs in subprocesses, in both orders.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from bench.kkt import kkt_report
from problems.errors import ScenarioError
from problems.ocp import Guess, Scalarization
from solvers import backend, make_solver
from solvers.acados import install
from tests.helpers import problem_for

ROOT = Path(__file__).resolve().parent.parent
TIGHT = {"tol": 1e-10}


def _python(code: str, env: dict[str, str], timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), **env})


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A clean cache folder for the module: MOMPC_CACHE_DIR points there while its tests run."""
    folder = tmp_path_factory.mktemp("acados-cache")
    patch = pytest.MonkeyPatch()
    patch.setenv("MOMPC_CACHE_DIR", str(folder))
    patch.delenv(install.OFFLINE_ENV, raising=False)
    yield folder
    patch.undo()


@pytest.fixture(scope="module")
def installed(cache):
    """The install on first use, in a process of its own: what it found (skips where acados cannot run)."""
    proc = _python("""
        import json, sys
        import casadi
        real = casadi.__file__
        from solvers.acados import install
        reason = install.unavailable()
        loaded = None
        if reason is None:
            install.load()
            loaded = casadi.__file__
            import casadi as again
            assert again.__file__ == real
        print(json.dumps({"reason": reason, "real": real, "after": loaded, "path": sys.path,
                          "home": str(install.home()), "separated": install.separated() if reason is None else None}))
    """, {"MOMPC_CACHE_DIR": str(cache)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    if info["reason"] is not None:
        pytest.skip(info["reason"])
    return info


@pytest.fixture(scope="module")
def reference():
    """IPOPT's tight solutions (WS, LO stage 1 and 2) per scenario, computed once."""
    found = {}

    def get(name):
        if name not in found:
            pb = problem_for(name)
            z0, P, cold = pb.start()
            ipopt = make_solver("ipopt", TIGHT)
            a = pb.logistic_alpha(z0[:7])
            ws = Scalarization((a, 1 - a))
            r_ws = ipopt.solve(pb.ocp, z0, P, ws, cold)
            r1 = ipopt.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
            lo = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(r1.J[0])),))
            r2 = ipopt.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
            assert r_ws.success and r1.success and r2.success
            found[name] = (pb, z0, P, cold, ws, r_ws, r1, lo, r2)
        return found[name]

    return get


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / max(1.0, np.max(np.abs(b))))


def _agrees(pb, z0, P, scal, s, r, nu=None):
    """Objective gap ≤ 1e-6 relative, or a KKT point (from the problem) no worse than IPOPT's."""
    gap = (s.objective - r.objective) / max(1.0, abs(r.objective))
    kkt = kkt_report(pb.ocp, z0, P, scal, s.U, nu).worst
    return abs(gap) <= 1e-6 or (gap <= 1e-6 and kkt <= max(1e-6, kkt_report(pb.ocp, z0, P, scal, r.U).worst)), gap, kkt


# -- install and availability ------------------------------------------------------------

def test_install_into_a_clean_cache_leaves_casadi_alone(installed, cache):
    home = Path(installed["home"])
    assert home == cache / f"acados-{install.VERSION}"
    marker = (home / "INSTALLED").read_text()
    assert f"{install.PACKAGE}=={install.VERSION}" in marker and "sha256:" in marker
    assert (home / "acados" / "acados_template" / "__init__.py").is_file()
    assert all(p.is_file() for p in [home / "acados" / "install" / "lib" / q.name for q in install.library_paths()])
    assert (home / "casadi").is_dir()  # the wheel's slim casadi lies there, unused
    assert installed["after"] == installed["real"] and str(cache) not in installed["real"]
    assert not any(str(cache) in p for p in installed["path"])  # neither <cache> nor its acados folder
    assert not list(cache.glob(".acados-*-*"))  # no temporary folder left
    if platform.system() == "Linux":
        assert installed["separated"]


def test_unavailable_without_the_wheel_or_a_compiler(tmp_path, monkeypatch):
    """No registry and an empty cache, an unusable cache, no compiler: a reason, and every other backend runs."""
    sqp, rti = backend("acados-sqp"), backend("acados-rti")
    monkeypatch.setenv("MOMPC_CACHE_DIR", str(tmp_path / "empty"))
    monkeypatch.setenv(install.OFFLINE_ENV, "1")
    reason = sqp.availability()
    assert reason.startswith(f"unavailable: could not install {install.PACKAGE}=={install.VERSION}"), reason
    assert rti.availability() == reason
    assert backend("ipopt").availability() is None
    with pytest.raises(ScenarioError, match="acados-sqp is not available here"):
        make_solver("acados-sqp")
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    monkeypatch.setenv("MOMPC_CACHE_DIR", str(blocked / "cache"))
    assert sqp.availability().startswith("unavailable: "), sqp.availability()
    monkeypatch.delenv(install.OFFLINE_ENV)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert "C compiler" in sqp.availability() and "no-such-cc" in sqp.availability()


@pytest.mark.skipif(platform.system() != "Linux", reason="the SONAME of acados' libhpipm is patched on Linux only")
@pytest.mark.parametrize("order", ["casadi-first", "acados-first"])
def test_coexists_with_casadis_hpipm_in_one_process(installed, cache, order):
    """CasADi's hpipm plugin and acados' HPIPM, loaded in either order, both solve (same SONAME, patched)."""
    proc = _python(f"""
        import casadi as ca
        from problems.ocp import Scalarization
        from solvers import make_solver
        from tests.helpers import problem_for

        def casadi_hpipm():
            x = ca.SX.sym("x", 2)
            qp = ca.qpsol("S", "hpipm", {{"x": x, "f": ca.dot(x, x) + x[0], "g": x[0] + x[1]}},
                          {{"print_time": False, "error_on_fail": False}})
            return abs(float(qp(lbg=-1, ubg=1)["f"]) + 0.125) < 1e-8

        def acados():
            pb = problem_for("paper-ws", horizon=5)
            z0, P, cold = pb.start()
            return make_solver("acados-sqp").solve(pb.ocp, z0, P, Scalarization((0.5, 0.5)), cold).success

        steps = [casadi_hpipm, acados, casadi_hpipm] if "{order}" == "casadi-first" else [acados, casadi_hpipm, acados]
        print([f() for f in steps])
    """, {"MOMPC_CACHE_DIR": str(cache)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "[True, True, True]"


# -- solves ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["paper-ws", "paper-lo", "circle-ws"])
def test_single_solves_match_ipopt(installed, reference, name):
    """WS, LO stage 1 and LO stage 2 from the cold start, both at tol 1e-10; multipliers in IPOPT's conventions."""
    pb, z0, P, cold, ws, r_ws, r1, lo, r2 = reference(name)
    solver = make_solver("acados-sqp", TIGHT)
    s = solver.solve(pb.ocp, z0, P, ws, cold)
    assert s.success, s.status
    ok, gap, kkt = _agrees(pb, z0, P, ws, s, r_ws)
    assert ok, (gap, kkt)
    np.testing.assert_array_equal(s.Z[0], z0)
    assert _rel(s.lam_dyn, r_ws.lam_dyn) <= 1e-6 and _rel(s.lam_u, r_ws.lam_u) <= 1e-6
    assert "build_s" in s.stats  # the first solve of the structure
    s1 = solver.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    assert s1.success, s1.status
    assert _agrees(pb, z0, P, Scalarization((1.0, 0.0)), s1, r1)[0]
    s2 = solver.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
    assert s2.success, s2.status
    ok, gap, kkt = _agrees(pb, z0, P, lo, s2, r2, s2.nu)
    assert ok, (gap, kkt)
    assert s2.J[0] <= lo.bounds[0][1] * (1 + 1e-9)  # J1 ≤ δ holds
    assert r2.nu[0] > 0 and s2.nu[0] >= 0  # J1 ≤ δ is active: ν must match
    np.testing.assert_allclose(s2.nu, r2.nu, rtol=1e-4)
    assert _rel(s2.lam_u, r2.lam_u) <= 1e-4 and _rel(s2.lam_dyn, r2.lam_dyn) <= 1e-4
    # Warm from its own solution: at most a polishing step; only the first solve of a structure reports build_s.
    again = solver.solve(pb.ocp, z0, P, ws, s.as_guess())
    assert again.success and again.iterations <= 2 and "build_s" not in again.stats
    # LO stage 2 likewise, converged at the start: its multipliers are consistent, a_0's bound included (whose
    # multiplier is the accumulator's π_0 = ν; left at 0, the start's stationarity residual was ν: 2 iterations).
    again = solver.solve(pb.ocp, z0, P, lo, s2.as_guess())
    assert again.success and again.iterations == 0, (again.status, again.iterations)


def test_closed_loop_matches_ipopt_and_rti_follows(installed):
    """paper-ws, 30 steps: the converged SQP follows IPOPT's closed loop to 1e-6 m; RTI stays within centimetres."""
    pb = problem_for("paper-ws")
    ref = run_closed_loop(pb, make_solver("ipopt", TIGHT), steps=30).table()
    sqp = run_closed_loop(pb, make_solver("acados-sqp", TIGHT), steps=30).table()
    rti = run_closed_loop(pb, make_solver("acados-rti"), steps=30).table()
    for tab in (sqp, rti):
        assert tab["success"].iloc[:-1].astype(bool).all(), tab["status"].value_counts()
    distance = lambda tab: float(np.max(np.hypot(tab["x"] - ref["x"], tab["y"] - ref["y"])))  # noqa: E731
    assert distance(sqp) <= 1e-6, distance(sqp)
    # RTI: one Gauss-Newton QP per step from the shifted plan (the first from the cold start): measured
    # 3.8 cm at most over these 30 steps, 3.8e-2 m; asserted loosely.
    print(f"acados-rti: largest distance to IPOPT's closed loop over 30 steps {distance(rti):.3g} m")
    assert distance(rti) <= 0.1
    assert set(sqp.filter(like="stat_").columns) >= {"stat_solver_s", "stat_overhead_s", "stat_qp_s"}


def test_statistics_time_limit_and_a_quiet_stdout(installed, capfd):
    """Declared statistics; wall = solver_s + overhead_s; a time limit ends in `timeout`; acados prints nothing."""
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    ws = Scalarization((0.5, 0.5))
    record = backend("acados-sqp").stats
    s = make_solver("acados-sqp", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    assert s.success and set(s.stats) <= set(record)
    assert s.stats["solver_s"] > 0 and abs(s.stats["solver_s"] + s.stats["overhead_s"] - s.solve_time_s) < 1e-12
    short = make_solver("acados-sqp", {**TIGHT, "time_limit": 1e-7}).solve(pb.ocp, z0, P, ws, cold)
    assert short.status == "timeout" and not short.success
    long = make_solver("acados-sqp", {**TIGHT, "time_limit": 60.0}).solve(pb.ocp, z0, P, ws, cold)
    assert long.success and _rel(long.U, s.U) <= 1e-8  # in chunks of iterations, the same solution
    capped = make_solver("acados-sqp", {**TIGHT, "max_iter": 1}).solve(pb.ocp, z0, P, ws, cold)
    assert capped.status == "max_iter" and not capped.success
    out = capfd.readouterr().out
    assert "maximum iterations" not in out and "QP solver" not in out, out
    rti = make_solver("acados-rti").solve(pb.ocp, z0, P, ws, s.as_guess())
    assert rti.success and rti.iterations == 1 and set(rti.stats) <= set(record)
    assert np.isnan(rti.stats["res_stat"])


def test_results_own_their_arrays(installed):
    """The shim maps each solution into buffers the next solve overwrites: a SolveResult's arrays are copies,
    and its J is the OCP's objectives at its (Z, U)."""
    pb = problem_for("paper-ws")
    z0, P, cold = pb.start()
    ws = Scalarization((0.5, 0.5))
    solver = make_solver("acados-rti")
    first = solver.solve(pb.ocp, z0, P, ws, cold)
    fields = ("Z", "U", "J", "lam_dyn", "lam_u", "lam_z", "nu")
    kept = {f: np.array(getattr(first, f)) for f in fields}
    second = solver.solve(pb.ocp, z0, P, ws, first.as_guess())
    assert not np.array_equal(second.U, first.U)  # another RTI step: the buffers changed
    assert all(np.array_equal(getattr(first, f), kept[f]) for f in fields)
    assert np.allclose(first.J, pb.ocp.evaluate(first.Z, first.U, P), rtol=1e-12, atol=0)
    assert first.objective == float(np.dot(ws.weights, first.J))


def test_records():
    for name, rti in (("acados-sqp", False), ("acados-rti", True)):
        b = backend(name)
        assert b.capabilities.rti is rti and b.capabilities.objective_bounds and b.capabilities.multipliers
        assert {"solver_s", "overhead_s", "build_s"} <= set(b.stats)
        assert b.process_conflicts == (() if platform.system() == "Linux" else ("libhpipm",))
        assert (b.approximate is not None) is rti
    with pytest.raises(ScenarioError, match="solver.cost"):
        backend("acados-rti").options(cost="EXTERNAL")  # Gauss-Newton has no EXTERNAL cost
    with pytest.raises(ScenarioError, match="solver.qp_solver"):
        backend("acados-sqp").options(qp_solver="OSQP")
    with pytest.raises(ScenarioError, match="solver.nu_retry"):
        backend("acados-rti").options(nu_retry=True)  # one QP per call: no retries
    with pytest.raises(ScenarioError, match="solver.full_step_iter"):
        backend("acados-rti").options(full_step_iter=10)


@pytest.mark.parametrize("name", ["paper-ws", "authors-lo-section5"])
def test_cold_solves_at_horizon_40_match_ipopt(installed, name):
    """Cold WS solves at N = 40 from the nominal start: IPOPT's objective to 1e-6, at acados' own KKT residuals.

    CONVEXIFY's exact-Hessian QPs break down there (HPIPM: NaN) and the Gauss-Newton fallback solves;
    the terminal set ξ̃_N = 0 of authors-lo-section5 needs the condensed QP (qp_solver AUTO). At N = 10
    that scenario's first QP is infeasible (the linearisation at the nominal start cannot reach
    ξ̃_N = 0 within the input bounds), which no setting of acados' SQP changes.
    """
    pb = problem_for(name, horizon=40)
    z0, P, cold = pb.start()
    ws = Scalarization((0.5, 0.5))
    r = make_solver("ipopt", TIGHT).solve(pb.ocp, z0, P, ws, cold)
    assert r.success, r.status
    s = make_solver("acados-sqp").solve(pb.ocp, z0, P, ws, cold)
    assert s.success, s.status
    assert abs(s.objective - r.objective) <= 1e-6 * abs(r.objective), (s.objective, r.objective)
    tol = backend("acados-sqp").options().tol
    assert max(s.stats[k] for k in ("res_stat", "res_eq", "res_ineq", "res_comp")) <= tol
    lbN, ubN = pb.ocp.terminal_bounds
    fixed = (lbN == ubN) & np.isfinite(lbN)
    assert fixed.any() == (name == "authors-lo-section5")
    np.testing.assert_allclose(s.Z[-1, fixed], lbN[fixed], atol=1e-8)
    assert _rel(s.U, r.U) <= 1e-3
    # Without the fallback the exact Hessian fails in a QP (the reason it exists): no success is claimed.
    alone = make_solver("acados-sqp", {"fallback": "NONE"}).solve(pb.ocp, z0, P, ws, cold)
    assert s.stats["acados_fallback"] == float(not alone.success)
    assert alone.success or alone.status in ("qp_failure", "nan_detected", "min_step"), alone.status


LO_STEPS = 120


@pytest.fixture(scope="module")
def paper_lo_loops(installed):
    """paper-lo's closed loops under IPOPT and acados-sqp, LO_STEPS steps each (computed once): tables."""
    pb = problem_for("paper-lo")
    return (run_closed_loop(pb, make_solver("ipopt"), steps=LO_STEPS).table(),
            run_closed_loop(pb, make_solver("acados-sqp"), steps=LO_STEPS).table())


def _retries(tab, bit):
    """The steps whose (last) solve ran a retry: acados_fallback's term ``bit`` (1, 2 or 4)."""
    return (np.nan_to_num(tab["stat_acados_fallback"].to_numpy(dtype=float)).astype(int) & bit) > 0


def test_lo_closed_loop_matches_ipopt_through_stage_2_failures(paper_lo_loops):
    """paper-lo, 45 steps: LO stage 2's exact-Hessian QPs fail on several steps (HPIPM: NaN after a short step);
    the PROJECT_REDUC_HESS fallback solves them, and the closed loop follows IPOPT's."""
    ref, sqp = (tab.iloc[:46] for tab in paper_lo_loops)  # a closed loop's first 45 steps do not see the rest
    assert sqp["success"].iloc[:-1].astype(bool).all(), sqp["status"].value_counts()
    assert _retries(sqp, 1).any()  # the failures this covers still occur
    distance = float(np.max(np.hypot(sqp["x"] - ref["x"], sqp["y"] - ref["y"])))
    assert distance <= 1e-5, distance


def test_lo_closed_loop_where_merit_backtracking_stalls(paper_lo_loops):
    """paper-lo, 120 steps: from step 57 on, LO stage 2 ends near its solution (J1 ≤ δ active, ν from 5e4 to
    1.6e5) with merit backtracking rejecting every step, creeping at alpha_min up to max_iter: 19 of these 120
    steps failed (max_iter) before the full-step continuation from that iterate (option full_step_iter).
    Now none fails, the continuation covers those steps, and the closed loop follows IPOPT's (1.8e-6 m
    measured over 200 steps, 0.7 mm before)."""
    ref, sqp = paper_lo_loops
    steps = sqp.iloc[:-1]
    assert steps["success"].astype(bool).all(), steps["status"].value_counts()
    stalled = _retries(steps, 2)
    assert stalled.sum() >= 5, int(stalled.sum())  # measured: 23 of these steps
    assert (steps.loc[stalled, "stat_acados_calls"] >= 2).all()  # the continuation's call counts with the first
    distance = float(np.max(np.hypot(sqp["x"] - ref["x"], sqp["y"] - ref["y"])))
    assert distance <= 1e-5, distance


def test_max_iter_beyond_the_default_does_not_crash(installed, cache):
    """max_iter is set per solve, and acados writes its per-iteration statistics unchecked into a buffer sized
    by the max_iter the solver was built with: built with acados' default (100), LO stage 2 at an unattainable
    tolerance ran 300 iterations and crashed the process (SIGSEGV). Run in a process of its own."""
    proc = _python("""
        from problems.ocp import Guess, Scalarization
        from solvers import make_solver
        from tests.helpers import problem_for

        pb = problem_for("paper-lo")
        z0, P, cold = pb.start()
        s = make_solver("acados-sqp", {"tol": 1e-14, "max_iter": 300})
        r1 = s.solve(pb.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
        lo = Scalarization((0.0, 1.0), ((0, pb.scenario.lo_delta(r1.J[0])),))
        r2 = s.solve(pb.ocp, z0, P, lo, Guess(r1.Z, r1.U))
        print(r1.success, r2.status, r2.iterations)
    """, {"MOMPC_CACHE_DIR": str(cache)})
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-3000:])
    ok, status, iterations = proc.stdout.strip().splitlines()[-1].split()
    assert ok == "True" and status in ("max_iter", "acceptable") and int(iterations) >= 300, proc.stdout
