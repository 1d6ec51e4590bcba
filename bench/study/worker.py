"""What a worker does with one run: the built problem from its cache, the closed loop, the run's row.

:func:`execute` takes a task (RunSpec.task(), plain data) and returns a result dict: the row's
fields (bench.study.store.COLUMNS) and the trajectory rows. It never raises: an exception in
the run becomes status ``error`` with its message.

The cache: a worker keeps the problems it has built keyed by the scenario's structure
(bench.study.spec.structure_key: the scenario without its initial state, duration, β, α, ε),
so the OCP object, and everything a backend caches on it through solvers.compiled.per_ocp
(NLP solvers, compiled functions, QP patterns), is reused by every run of that structure. A
run gets the cached problem with its own scenario (dataclasses.replace), and a fresh solver.
"""

from __future__ import annotations

import ctypes
import math
import os
import socket
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
BUDGETS_S = {"100us": 1e-4, "1ms": 1e-3, "10ms": 1e-2}  # real-time budgets per step (and dt)
SHIFT_MS = 1.0  # shift of the geometric mean of the step time [ms]

_LOCK = threading.Lock()
_PROBLEMS: dict[str, Any] = {}
_PLANTS: dict[str, Any] = {}
_MAX_CACHED = 64
_PINNED = False


class RunTimeout(Exception):
    """The run passed its time limit (raised between steps)."""


def pin_threads() -> None:
    """One BLAS/OpenMP thread in this process: the environment for libraries loaded later, and the
    thread pools of those already loaded (OpenBLAS, OpenMP) through their own calls."""
    global _PINNED
    if _PINNED:
        return
    _PINNED = True
    for var in THREAD_VARS:
        os.environ[var] = "1"
    try:
        import threadpoolctl  # optional

        threadpoolctl.threadpool_limits(1)
        return
    except Exception:  # noqa: BLE001 - not installed: the libraries' own calls below
        pass
    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            libs = {line.split()[-1] for line in fh if ".so" in line and "/" in line}
    except OSError:
        return
    for lib in libs:
        name = os.path.basename(lib)
        symbols = []
        if "openblas" in name:
            symbols = ["openblas_set_num_threads", "openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                       "scipy_openblas_set_num_threads64_"]
        elif "gomp" in name or "libomp" in name or "iomp" in name:
            symbols = ["omp_set_num_threads"]
        if not symbols:
            continue
        try:
            handle = ctypes.CDLL(lib)
        except OSError:
            continue
        for sym in symbols:
            fn = getattr(handle, sym, None)
            if fn is not None:
                try:
                    fn(1)
                except Exception:  # noqa: BLE001
                    pass


def worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _cached(cache: dict, key: str, build):
    with _LOCK:
        if key in cache:
            return cache[key], True
    value = build()
    with _LOCK:
        if len(cache) >= _MAX_CACHED:
            cache.pop(next(iter(cache)))
        cache[key] = value
    return value, False


def problem_for(scenario, structure: str):
    """(the built problem with this scenario, whether the cache had it)."""
    from problems.build import build_problem

    built, hit = _cached(_PROBLEMS, structure, lambda: build_problem(scenario))
    return (built if built.scenario == scenario else replace(built, scenario=scenario)), hit


def plant_for(scenario, structure: str):
    """The run's plant (bench.closed_loop.scenario_plant), shared by the runs of one structure and plant."""
    from bench.closed_loop import scenario_plant

    settings = scenario.plant
    key = f"{structure}|{settings.mismatch!r}|{settings.current_vector()!r}"
    return _cached(_PLANTS, key, lambda: scenario_plant(scenario))[0]


def _ms(values: np.ndarray, fn) -> float | None:
    values = values[np.isfinite(values)]
    return float(fn(values)) * 1e3 if values.size else None


def _finite(x: Any) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def step_figures(rows: list[dict], dt: float) -> dict:
    """Timing and success numbers of the applied steps (rows without the final state row)."""
    times = np.array([r.get("solve_time_s", np.nan) for r in rows], dtype=float)
    ok = np.array([r.get("success") is True for r in rows], dtype=bool)
    steady = times[1:]
    counts: dict[str, int] = {}
    for r in rows:
        word = str(r.get("status", "")).split(":")[0]
        counts[word] = counts.get(word, 0) + 1
    figures = {
        "first_solve_ms": _ms(times[:1], np.max),
        "median_solve_ms": _ms(steady, np.median), "p95_solve_ms": _ms(steady, lambda v: np.percentile(v, 95)),
        "max_solve_ms": _ms(steady, np.max), "mean_solve_ms": _ms(steady, np.mean),
        "median_all_ms": _ms(times, np.median),
        # Σ log(t + shift) over every applied step (t in ms, failed steps at their time): the shifted
        # geometric mean of any set of runs is exp(Σ / n) − shift.
        "log_shifted_sum": float(np.sum(np.log(np.where(np.isfinite(times), times * 1e3, 0.0) + SHIFT_MS))),
        "ok_within_dt": int(np.sum(ok & (times <= dt))),
        "step_statuses": counts,
    }
    for name, budget in BUDGETS_S.items():
        figures[f"ok_within_{name}"] = int(np.sum(ok & (times <= budget)))
    return figures


def _cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def execute(task: dict) -> dict:
    """One run: never raises; the result's ``status`` says how it ended."""
    pin_threads()
    started = time.time()
    t0 = time.perf_counter()
    c0 = _cpu()
    result: dict[str, Any] = {"run_key": task["run_key"], "worker": worker_id(), "started_at": started,
                              "rows": None, "status": "error", "message": ""}
    try:
        result.update(_run(task, t0))
    except RunTimeout as exc:
        result.update(status="timeout", message=str(exc))
    except Exception as exc:  # noqa: BLE001 - a run that cannot run is a recorded outcome
        result.update(status="error", message=f"{type(exc).__name__}: {exc}".splitlines()[0][:500])
    result["wall_s"] = time.perf_counter() - t0
    result["cpu_s"] = _cpu() - c0  # CPU time of this process and its children (a C compiler): less load-sensitive
    result["finished_at"] = time.time()
    return result


def _run(task: dict, t0: float) -> dict:
    from bench.closed_loop import run_closed_loop
    from problems.scenario import parse_scenario
    from solvers import configuration

    limit = float(task["time_limit_s"])
    scenario = parse_scenario({k: (dict(v) if isinstance(v, dict) else v) for k, v in task["scenario"].items()},
                              name=task["name"])
    if task.get("role") == "reference":  # the reference configuration: its own options and record
        from solvers import reference

        config = reference()
        if config.label != task["label"]:
            raise RuntimeError(f"the reference is {config.label}, not {task['label']}")
    else:
        config = configuration(task["label"])
    b0 = time.perf_counter()
    problem, hit = problem_for(scenario, task["structure"])
    plant = plant_for(scenario, task["structure"])
    solver = config.make(task["options"])
    build_s = time.perf_counter() - b0

    def progress(k: int, steps: int, row: dict) -> None:
        if time.perf_counter() - t0 > limit:
            raise RunTimeout(f"past the time limit of {limit:g} s at step {k} of {steps}")

    log = run_closed_loop(problem, solver, plant=plant, steps=int(task["steps"]), progress=progress)
    m = log.metrics()
    applied = log.rows[:-1]
    figures = step_figures(applied, scenario.dt)
    ended = getattr(log, "status", "completed")
    failed = int(m["failed_steps"])
    errors = sum(n for w, n in figures["step_statuses"].items() if w == "error")
    if ended != "completed":
        status = ended
    elif errors:
        status = "error"
    elif failed:
        status = "failed"
    else:
        status = "ok"
    message = ""
    if status != "ok":
        bad = next((r["status"] for r in applied if not r.get("success")), "")
        message = str(bad)[:500]
    return {
        "status": status, "message": message, "rows": log.rows, "cached": int(hit), "build_s": build_s,
        "steps": int(m["steps"]), "failed_steps": failed,
        "rms_path_error": _finite(m["rms_path_error_second_half"]), "final_path_error": _finite(m["final_path_error"]),
        "mean_surge_last_5s": _finite(m["mean_surge_last_5s"]),
        "max_bound_violation": _finite(m.get("max_constraint_violation")),
        "convergence_time_s": _finite(m.get("convergence_time_s")),
        "integrated_path_error": _finite(m.get("integrated_path_error")),
        "control_effort": _finite(m.get("control_effort")),
        "summary": m, "meta": log.meta(), "record": config.record(task["options"]),
        **figures,
    }
