"""Small synthetic result files with known numbers, for the report tests."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pandas as pd

DT = 0.1
# Per-step solve times [s]: ipopt has one step over dt; "fastqp" fails its third step.
TIMES = {"ipopt": [0.002, 0.002, 0.004, 0.002, 0.2], "fastqp": [0.001, 0.001, 0.003, 0.001, 0.001]}
SUCCESS = {"ipopt": [True] * 5, "fastqp": [True, True, False, True, True]}
ITERATIONS = {"ipopt": [10, 8, 6, 6, 5], "fastqp": [3, 3, 50, 2, 2]}
# fastqp's QP-solver share of each step's time (its stat qp_solver_s); ipopt reports none.
QP_SHARE = {"ipopt": None, "fastqp": [0.5, 0.4, 0.2, 0.6, 0.5]}
# The new fields of run.json (docs/formats.md): the backend's own record and the vehicle.
AGREEMENT_TOL = {"ipopt": 1e-6, "fastqp": 1e-4}
APPROXIMATE = {"ipopt": None, "fastqp": "first-order QP iterations (test)"}
VEHICLE = {"M_u": 283.6, "M_v": 593.2, "M_r": 29.0, "X_u": 26.9, "Y_v": 35.8, "N_r": 3.5,
           "D_u": 241.3, "D_v": 503.8, "D_r": 76.9}
U_REF = 0.5


def backend_record(solver: str) -> dict:
    """run.json's backend_record; ipopt is the reference of these fixtures."""
    return {
        "name": solver, "label": solver, "method": f"{solver}: a test backend", "options": {"tol": 1e-8},
        "agreement_tol": AGREEMENT_TOL[solver], "approximate": APPROXIMATE[solver], "reference": solver == "ipopt",
        "capabilities": {"objective_bounds": True, "state_bounds": solver == "ipopt", "multipliers": True, "rti": False},
        "stats": {"qp_time_s": {"unit": "s", "meaning": "time in the QP solver"}},
    }


RUN_FILES = ("trajectory.csv", "summary.json", "path.csv", "run.json")


def seal(d: Path) -> Path:
    """Write run directory ``d``'s manifest (docs/formats.md) for the files as they are now."""
    try:
        meta = json.loads((d / "run.json").read_bytes())
    except ValueError:  # a damaged run.json (fuzzing) is sealed as it is
        meta = None
    if isinstance(meta, dict):
        meta.setdefault("run_key", f"fixture-{d.name}")
        (d / "run.json").write_text(json.dumps(meta))
    key = meta.get("run_key") if isinstance(meta, dict) else "fixture"
    files = {n: hashlib.sha256((d / n).read_bytes()).hexdigest() for n in RUN_FILES if (d / n).is_file()}
    (d / "manifest.json").write_text(json.dumps({"run_key": key, "files": files, "complete": True}))
    return d


def write_run(root: Path, scenario: str, solver: str, old_format: bool = False) -> Path:
    return write_run_dir(root / "runs" / scenario / solver, scenario, solver, old_format)


def write_run_dir(d: Path, scenario: str, solver: str, old_format: bool = False, **meta_changes) -> Path:
    """One closed-loop run directory of ``solver`` (a key of TIMES); ``meta_changes`` go into run.json."""
    d.mkdir(parents=True)
    rows = []
    for k in range(6):
        last = k == 5
        rows.append({
            "t": k * DT, "x": 0.1 * k, "y": 0.5 - 0.1 * k, "psi": 0.0, "u": 0.2 + 0.05 * k, "v": 0.0, "r": 0.0,
            "s": 0.1 * k, "Fu": None if last else 10.0 * k, "Fv": None if last else -5.0, "Fr": None if last else 1.0,
            "vs": None if last else 0.5, "alpha": None if last else 0.9, "nu": None, "J1": None if last else 1.0 / (k + 1),
            "J2": None if last else 2.0, "solve_time_s": None if last else TIMES[solver][k],
            "status": None if last else ("ok" if SUCCESS[solver][k] else "Maximum_Iterations_Exceeded"),
            "success": None if last else SUCCESS[solver][k], "J1_star": None, "delta": None,
            "iterations": None if last else ITERATIONS[solver][k], "sdot": None,
            **({} if old_format else {"stat_qp_time_s": None if last else 0.5 * TIMES[solver][k],
                                      "ctrl_J_alpha": None if last or k == 2 else 1.5}),
            **({} if old_format or QP_SHARE[solver] is None else
               {"stat_qp_solver_s": None if last else QP_SHARE[solver][k] * TIMES[solver][k]}),
        })
    pd.DataFrame(rows).to_csv(d / "trajectory.csv", index=False)
    pd.DataFrame({"s": [0.0, 1.0], "x": [0.0, 1.0], "y": [0.0, 0.0]}).to_csv(d / "path.csv", index=False)
    meta = {
        "label": solver, "backend": solver, "scenario": scenario, "solver": solver, "formulation": "ws",
        "u_ref": U_REF, "force_max": [500, 500, 500], "vs_min": 0.0, "vs_max": 2.0, "dt": DT,
    }
    if not old_format:
        meta.update(backend_record=backend_record(solver), vehicle=VEHICLE)
    meta.update(meta_changes)
    (d / "run.json").write_text(json.dumps({k: v for k, v in meta.items() if v is not None}))
    (d / "summary.json").write_text(json.dumps({
        "steps": 5, "failed_steps": SUCCESS[solver].count(False), "final_path_error": 0.01,
        "rms_path_error_second_half": 0.02 if solver == "ipopt" else 0.03, "mean_surge_last_5s": 0.4,
    }))
    return seal(d)


def write_results(root: Path, old_format: bool = False) -> Path:
    """Two backends on one scenario, a solve study, a scaling study, an environment, a benchmark file.

    ``old_format``: as written before backend_record, vehicle, agreement_tol and extra_info.reference existed.
    """
    for solver in TIMES:
        write_run(root, "synt-ws", solver, old_format)
    solves = []
    for solver, gaps in (("ipopt", [0.0, 1e-9]), ("fastqp", [2e-7, None])):
        for step, gap in zip((20, 40), gaps):
            solves.append({"scenario": "synt-ws", "solver": solver, "backend": solver, "case": "ws", "start": "cold",
                           "step": step, "t": step * DT, "status": "ok" if gap is not None else "failed",
                           "success": gap is not None, "solve_time_s": 0.003 if solver == "ipopt" else 0.001,
                           "iterations": 7, "objective": 10.0, "ref_objective": 10.0, "objective_gap_rel": gap,
                           "u_gap_rel": gap, "kkt": None if gap is None else 1e-9, "agrees": gap is not None,
                           **({} if old_format else {"agreement_tol": AGREEMENT_TOL[solver]})})
    pd.DataFrame(solves).to_csv(root / "solves.csv", index=False)
    scaling = [{"scenario": "synt-ws", "solver": s, "backend": s, "horizon": N, "steps": 25, "failed_steps": 0,
                "median_step_s": c * N, "p95_step_s": c * N, "max_step_s": c * N, "median_iterations": 3, "status": ""}
               for s, c in (("ipopt", 1e-4), ("fastqp", 1e-5)) for N in (10, 20, 40)]
    pd.DataFrame(scaling).to_csv(root / "scaling.csv", index=False)
    (root / "environment.json").write_text(json.dumps({
        "date_utc": "2026-12-12T00:00:00+00:00", "cpu_model": "Test CPU", "cpu_count": 2, "affinity_cpus": 2,
        "platform": "test", "python": "3.11", "packages": {"casadi": "3.8"}, "git_commit": "abc123", "git_dirty": False,
    }))
    def extra(solver: str, iterations: int) -> dict:
        new = {"reference": solver == "ipopt", "agreement_tol": AGREEMENT_TOL[solver]}
        return {"iterations": iterations, **({} if old_format else new)}

    (root / "bench.json").write_text(json.dumps({"machine_info": {}, "benchmarks": [
        {"group": "warm solve: synt-ws", "name": "test_warm[ipopt]", "params": {"config": "ipopt"},
         "stats": {"median": 0.003, "min": 0.002, "iqr": 0.0005, "rounds": 10}, "extra_info": extra("ipopt", 5)},
        {"group": "warm solve: synt-ws", "name": "test_warm[fastqp]", "params": {"config": "fastqp"},
         "stats": {"median": 0.0006, "min": 0.0005, "iqr": 0.0001, "rounds": 40}, "extra_info": extra("fastqp", 2)},
    ]}))
    return root


EXPERIMENTS = [  # run, purpose, formulation, conventions, input_reference, epsilon, surge, J1* increases
    ("ws-paper-beta1", "WS as printed", "ws", "paper", "none", "", 0.7968, None),
    ("lo-paper", "LO as printed (default ε)", "lo", "paper", "none", "0.01 J1*", 0.0223, 0),
    ("lo-paper-epsrel1", "LO with a larger relative ε", "lo", "paper", "none", "1 J1*", 0.0566, 0),
    ("lo-paper-eps100", "LO with an absolute ε", "lo", "paper", "none", "100", 0.7403, 82),
    ("lo-authors", "LO as printed (default ε)", "lo", "authors", "feedforward", "0.01 J1*", 0.2765, 73),
    ("lo-authors-eps100", "LO with an absolute ε", "lo", "authors", "feedforward", "100", 1.0026, 90),
    ("ws-paper-beta1-feedforward", "paper preset, input penalty on ω − ω_ref", "ws", "paper", "feedforward", "",
     1.0084, None),
]


def write_reproduction(root: Path, vehicle: dict | None = VEHICLE, u_ref: float = 1.0,
                       solver_column: bool = True) -> Path:
    """What ``mompc reproduce`` writes, small: runs/<label>/, claims.csv, experiments.csv (no pareto.csv)."""
    labels = [f"ws-{c}-beta{b}" for c in ("paper", "authors") for b in ("0.1", "1", "10")]
    labels += ["lo-paper", "lo-authors", "ws-paper-beta1-feedforward"]
    for label in labels:
        write_run_dir(root / "runs" / label, "paper-" + label[:2], "ipopt", label=label, u_ref=u_ref,
                      formulation=label[:2], vehicle=vehicle, backend=None, backend_record=None)
    claims = [{"solver": s, "claim": "WS (β = 1): surge settles at u_r", "conventions": c,
               "measured": "mean surge over the last 5 s = 0.797 m/s", "criterion": "|ū − u_r| ≤ 0.05 m/s",
               "holds": c == "authors"} for s in ("ipopt", "fastqp") for c in ("paper", "authors")]
    df = pd.DataFrame(claims)
    (df if solver_column else df[df.solver == "ipopt"].drop(columns="solver")).to_csv(root / "claims.csv", index=False)
    cols = ["run", "purpose", "formulation", "conventions", "input_reference", "epsilon", "mean_surge_last_5s",
            "J1_star_increases"]
    exp = pd.DataFrame(EXPERIMENTS, columns=cols).assign(convergence_time_s=0.7, failed_steps=0)
    exp["J1_star_increases"] = exp["J1_star_increases"].astype("Int64")
    exp.to_csv(root / "experiments.csv", index=False)
    return root
