"""Closed-loop runs of Algorithms 1 and 2: measure, decide, apply ω_0 for dt, repeat."""

from __future__ import annotations

import hashlib
import sys
from dataclasses import asdict, dataclass
from pathlib import Path as FsPath
from typing import Any, Callable

import numpy as np
import pandas as pd

from bench.controller import MOMPCController
from bench.metrics import metrics_from_table, path_error_column
from bench.serialize import dumps, write_csv, write_json
from problems.plant import Plant
from problems.problem import MOMPCProblem, state_size
from problems.scenario import Scenario
from reports.read import MANIFEST_FILE, RUN_FILES
from solvers import Solver

TRAJECTORY_COLUMNS = (
    "t", "x", "y", "psi", "u", "v", "r", "s", "Fu", "Fv", "Fr", "vs",
    "alpha", "nu", "J1", "J2", "solve_time_s", "status", "success",
    "J1_star", "delta", "iterations", "sdot",  # beyond the contract's columns: appended
)
STATE_COLUMNS = ("x", "y", "psi", "u", "v", "r", "s", "sdot")  # ξ; ṡ only under (39)


@dataclass
class ClosedLoopLog:
    """Per-step records: rows[k] holds the state at t_k and what was applied on [t_k, t_k+1)."""

    problem: MOMPCProblem
    solver: str
    rows: list[dict]
    status: str = "completed"  # how the run ended: RUN_STATUSES

    def state(self, k: int) -> tuple[np.ndarray, float]:
        """(ξ measured at t_k, the path input applied before it: v_s⁻, 0 at k = 0)."""
        row = self.rows[k]
        xi = np.array([row[n] for n in STATE_COLUMNS[: len(self.problem.initial_xi())]], dtype=float)
        return xi, 0.0 if k == 0 else float(self.rows[k - 1]["vs"])

    def column(self, name: str) -> np.ndarray:
        return np.array([np.nan if r.get(name) is None else r[name] for r in self.rows], dtype=float)

    def table(self) -> pd.DataFrame:
        """The rows as a table (missing values NaN), as trajectory.csv holds them."""
        return pd.DataFrame([{k: np.nan if v is None else v for k, v in r.items()} for r in self.rows])

    def meta(self) -> dict[str, Any]:
        """The run's settings, as run.json holds them (docs/formats.md)."""
        sc, ocp = self.problem.scenario, self.problem.ocp
        return {
            "scenario": sc.name, "solver": self.solver,
            "formulation": sc.formulation, "conventions": sc.conventions_name,
            "switches": {k: getattr(sc.conventions, k)
                         for k in ("integrator", "input_reference", "feedforward", "stage_range", "speed_reference",
                                   "path_dynamics")},
            "beta": sc.beta if sc.formulation == "ws" and sc.alpha is None else None,
            "alpha": sc.alpha, "u_ref": sc.u_ref, "force_max": list(sc.force_max),
            # Bounds of the `vs` column, the path input (v_s, or s̈ under (39)).
            "vs_min": float(ocp.lbu[3]), "vs_max": float(ocp.ubu[3]),
            "horizon": sc.horizon, "dt": sc.dt, "weights": sc.weights_name,
            "path": {"type": sc.path.kind, **sc.path.params},
            "vehicle": asdict(sc.vehicle),
            "coordinates": sc.coordinates,  # Section V (docs/section5.md)
            **({"plant": sc.plant.as_table()} if not sc.plant.nominal else {}),
            **({"terminal": sc.terminal, "alpha_rule": sc.alpha_rule, "epsilon_rule": sc.epsilon_rule,
                "q_eps": sc.q_eps, "Q_eps": sc.Q_eps, "epsilon_max": sc.epsilon_max, "epsilon_offset": sc.epsilon_offset}
               if sc.coordinates == "error" else {}),
        }

    def path_errors(self) -> np.ndarray:
        """‖(x, y) − p(s)‖ at every logged time (NaN where the state is not finite)."""
        return path_error_column(self.table(), self.problem.path_point)

    def metrics(self) -> dict[str, Any]:
        """The summary.json fields (docs/formats.md; the added ones in docs/validation.md)."""
        return metrics_from_table(self.table(), self.meta(), self.problem.path_point)

    def status_counts(self) -> dict[str, int]:
        """How many steps ended with each status word (its text up to the first ':')."""
        counts: dict[str, int] = {}
        for row in self.rows[:-1]:
            word = str(row.get("status", "")).split(":")[0]
            counts[word] = counts.get(word, 0) + 1
        return counts


# Guards of every closed-loop step (docs/formats.md): a step that breaks one ends the run with its status
# (bench.metrics.RUN_STATUSES).
BOUND_RTOL = 1e-9  # an applied input beyond its bound by more than this (relative to max(1, |bound|))
DIVERGENCE_FACTOR, DIVERGENCE_MARGIN_M = 10.0, 5.0  # path error bound: 10 × the initial distance + 5 m


def divergence_bound(problem: MOMPCProblem) -> float:
    """The path error beyond which a run counts as diverged: 10 × the initial distance + 5 m."""
    return DIVERGENCE_FACTOR * problem.path_error(problem.initial_xi()) + DIVERGENCE_MARGIN_M


def _guard(problem: MOMPCProblem, omega: np.ndarray, xi_next: np.ndarray, bound: float) -> str | None:
    """Why the step (ω applied, ξ reached) ends the run, or None."""
    ocp = problem.ocp
    excess = np.maximum(omega - ocp.ubu, ocp.lbu - omega) / np.maximum(1.0, np.abs(np.where(
        omega > ocp.ubu, ocp.ubu, ocp.lbu)))
    if not np.all(np.isfinite(omega)) or np.max(excess) > BOUND_RTOL:
        return f"bound_violation: applied input {np.array2string(omega, precision=4)} outside its bounds"
    if not np.all(np.isfinite(xi_next)):
        return "non_finite: the plant's state is not finite"
    error = problem.path_error(xi_next)
    if not error <= bound:
        return f"diverged: path error {error:.3g} m > {bound:.3g} m"
    return None


def scenario_plant(scenario: Scenario) -> Plant:
    """The plant of the scenario's ``[plant]`` section: the model (2) with its coefficients × (1 + mismatch) and a
    constant current added to (ẋ, ẏ); the controller's own model when the section is empty."""
    settings = scenario.plant
    return Plant(scenario, vehicle=settings.vehicle(scenario.vehicle), current=settings.current_vector())


def scenario_measurement(scenario: Scenario) -> Callable[[np.ndarray], np.ndarray] | None:
    """ξ ↦ ξ + Gaussian noise of ``plant.noise`` on (x, y, ψ, u, v, r), from a generator seeded with
    ``plant.noise_seed`` at every call of this function (one per run); None without noise. s (and ṡ) are the
    controller's own, not measured."""
    settings = scenario.plant
    if settings.noise is None or not any(settings.noise):
        return None
    n = state_size(scenario)
    rng = np.random.default_rng(settings.noise_seed)
    sigma = np.zeros(n)
    sigma[:6] = settings.noise

    def measure(xi: np.ndarray) -> np.ndarray:
        return np.asarray(xi, dtype=float) + sigma * rng.standard_normal(n)

    return measure


def run_closed_loop(
    problem: MOMPCProblem,
    solver: Solver,
    plant: Plant | None = None,
    steps: int | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
    measure: Callable[[np.ndarray], np.ndarray] | None = None,
    max_path_error: float | None = None,
) -> ClosedLoopLog:
    """Simulate ``steps`` sampling periods (the scenario's duration by default).

    ``plant`` may differ from the controller's model (another vehicle, a current);
    ``measure`` maps the plant's state to what the controller is given (e.g. seeded
    noise). Both default to the scenario's ``[plant]`` section (:func:`scenario_plant`,
    :func:`scenario_measurement`). Every step is guarded: an applied input outside its bounds, a non-finite
    state, or a path error above ``max_path_error`` (default: the scenario's, else :func:`divergence_bound`)
    ends the run; the step's row then carries that status and ``log.status`` its kind.
    """
    sc = problem.scenario
    plant = plant or scenario_plant(sc)
    if measure is None:
        measure = scenario_measurement(sc)
    steps = sc.steps if steps is None else steps
    if max_path_error is None:
        max_path_error = sc.max_path_error
    bound = divergence_bound(problem) if max_path_error is None else max_path_error
    controller = MOMPCController(problem, solver)
    xi = problem.initial_xi()
    vs_prev = 0.0
    s_clock = xi[6]
    rows: list[dict] = []
    status = "completed"
    for k in range(steps):
        seen = xi if measure is None else np.asarray(measure(xi), dtype=float)
        s_r0 = seen[6] if sc.conventions.speed_reference == "restart" else s_clock
        d = controller.decide(seen, vs_prev, s_r0)
        row = _state_row(k * sc.dt, xi)
        J = d.result.J if d.success else (np.nan, np.nan)  # the objectives of the applied plan
        row.update(
            Fu=d.omega[0], Fv=d.omega[1], Fr=d.omega[2], vs=d.omega[3], alpha=d.alpha, nu=d.nu,
            J1=float(J[0]), J2=float(J[1]), J1_star=d.J1_star, delta=d.delta,
            solve_time_s=d.solve_time_s, iterations=d.iterations, status=d.status, success=d.success,
        )
        row.update({f"stat_{key}": v for key, v in d.stats.items()})
        row.update({f"ctrl_{key}": float(v) for key, v in d.controller.items()})
        rows.append(row)
        xi_next = plant.step(xi, d.omega)
        broken = _guard(problem, d.omega, xi_next, bound)
        if broken is not None:
            row.update(status=f"{broken} (after: {d.status})", success=False)
            status = broken.split(":")[0]
        if progress is not None:
            progress(k + 1, steps, row)
        xi = xi_next
        vs_prev = float(d.omega[3])
        s_clock = problem.advance_clock(s_clock)
        if broken is not None:
            break
    rows.append(_state_row(len(rows) * sc.dt, xi))
    return ClosedLoopLog(problem, solver.name, rows, status)


def _state_row(t: float, xi: np.ndarray) -> dict:
    """The measured state; ṡ (a state only under the path dynamics (39)) in ``sdot``."""
    return {"t": round(t, 12), **dict(zip(STATE_COLUMNS, map(float, xi)))}


def stderr_progress(label: str, every: int = 20) -> Callable[[int, int, dict], None]:
    """A progress printer for long runs: one line every ``every`` steps."""

    def report(k: int, steps: int, row: dict) -> None:
        if k % every == 0 or k == steps:
            print(f"  {label}: step {k}/{steps}, t = {row['t']:.1f} s, "
                  f"solve {1e3 * row['solve_time_s']:.1f} ms, {row['status']}", file=sys.stderr, flush=True)

    return report




def run_key(meta: dict, record: dict | None) -> str:
    """A hash of what defines a run: its settings and the configuration's record."""
    return hashlib.sha256(dumps({"meta": meta, "record": record}, sort_keys=True).encode()).hexdigest()[:20]


def write_run(log: ClosedLoopLog, out_dir: str | FsPath, record: dict | None = None, label: str | None = None) -> dict:
    """Write trajectory.csv, summary.json, path.csv, run.json, then manifest.json (docs/formats.md).

    ``record`` is the backend record of the configuration that ran (Configuration.record):
    run.json carries it as ``backend_record``, and its label names the run. A previous
    run's files in the directory are removed first, and the manifest (the run key and the
    files' hashes) is written last: a directory without a complete manifest holds no
    finished run.
    """
    out = FsPath(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in (MANIFEST_FILE, *RUN_FILES):
        (out / name).unlink(missing_ok=True)
    # The backend's own per-step numbers (stat_) and the controller's (ctrl_) follow the fixed columns.
    extra = sorted({k for row in log.rows for k in row if k.startswith(("stat_", "ctrl_"))})
    write_csv(out / "trajectory.csv", TRAJECTORY_COLUMNS + tuple(extra), log.rows)
    summary = log.metrics()
    write_json(out / "summary.json", summary)
    s = log.column("s")
    s = s[np.isfinite(s)]  # a run ended by a non-finite state has one last row that is not
    s_grid = np.linspace(min(0.0, s.min(initial=0.0)) - 0.5, s.max(initial=0.0) + 1.0, 600)
    write_csv(out / "path.csv", ("s", "x", "y"),
              ({"s": sv, **dict(zip("xy", map(float, log.problem.path_point(sv))))} for sv in s_grid))
    label = label or (record or {}).get("label") or log.problem.scenario.name
    meta = log.meta()
    key = run_key(meta, record)
    write_json(out / "run.json", {"label": label, **meta, "backend_record": record, "run_key": key})
    files = {name: hashlib.sha256((out / name).read_bytes()).hexdigest() for name in RUN_FILES}
    write_json(out / MANIFEST_FILE, {"run_key": key, "files": files, "complete": True})
    return summary
