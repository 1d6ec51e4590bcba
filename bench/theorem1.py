"""Theorem 1 (WS/LO dual-weight equivalence), checked at one state, for any backend.

Solve LO stage 1 (18a) for J1*, stage 2 (22) with δ = J1* + ε, take ν, set α = ν/(1+ν)
(ᾱ = α/(1−α) = ν, docs/paper.md, item 10). Then (a) the KKT residual (23) of WS (21) at the LO
point, computed from the problem (bench.kkt); (b) WS warm-started at the LO point; (c) WS
from a cold start, which on the nonconvex problem may land at another local minimum.

The proof has two cases: J1 ≤ δ active (Case 1, ν ≥ 0) and inactive (Case 2, ν = α = 0).
At ε = 0 the feasible set of (22) is the set of J1 minimisers, where ∇J1 vanishes on the
free inputs: no constraint qualification holds and ν need not exist (it grows without
bound as ε → 0). What a backend does there is reported, not hidden.

Every case is a dict of plain floats, ints, bools, strings, lists and None (JSON-able).
"""

from __future__ import annotations

import math

import numpy as np

from bench.kkt import kkt_report
from problems.ocp import Guess, Scalarization
from problems.problem import MOMPCProblem
from solvers import Configuration, Solver, guarded_solve, reference
from solvers.result import SolveResult

# A cold-start WS solution counts as "the same point" below this relative distance in U.
SAME_POINT_RTOL = 1e-6
# J1 above δ by more than this (relative) counts as violating the LO constraint.
VIOLATION_RTOL = 1e-6
# J1 within this of δ (relative) with ν > 0 counts as the active Case 1.
ACTIVE_RTOL = 1e-6
# ν below this counts as zero when a relative spread across backends is formed.
NU_ZERO = 1e-8
# Default ε of the two proof cases, as fractions of the span J1(U2) − J1*, U2 the minimiser of J2:
# well inside (Case 1) and well beyond it (Case 2).
ACTIVE_FRACTION = 0.1
INACTIVE_FRACTION = 2.0


def _f(x) -> float | None:
    """A plain float, None where not finite."""
    x = float(x)
    return x if math.isfinite(x) else None


def _solve_info(r: SolveResult) -> dict:
    return {"status": r.status, "success": bool(r.success), "iterations": int(r.iterations),
            "solve_time_s": float(r.solve_time_s)}


def j2_minimiser_span(problem: MOMPCProblem, solver: Solver, xi: np.ndarray | None = None) -> dict:
    """J1*, and J1, J2 at the minimiser of J2 alone: the ε beyond which J1 ≤ δ is inactive."""
    z0, P, cold = problem.start(xi)
    r1 = guarded_solve(solver, problem.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    r2 = guarded_solve(solver, problem.ocp, z0, P, Scalarization((0.0, 1.0)), cold)
    return {"J1_star": _f(r1.J[0]), "J2_at_J1_star": _f(r1.J[1]), "J1_at_J2_star": _f(r2.J[0]),
            "J2_star": _f(r2.J[1]), "span": _f(r2.J[0] - r1.J[0]), "success": bool(r1.success and r2.success)}


def proof_epsilons(problem: MOMPCProblem, solver: Solver, xi: np.ndarray | None = None) -> list[float]:
    """ε = 0 (no constraint qualification), one ε of Case 1 and one of Case 2, from the span of J1."""
    span = j2_minimiser_span(problem, solver, xi)["span"]
    if span is None or span <= 0:
        raise ValueError(f"no J1 span between the minimisers of J1 and J2 ({span}); pass epsilons")
    return [0.0, ACTIVE_FRACTION * span, INACTIVE_FRACTION * span]


def theorem1_case(problem: MOMPCProblem, solver: Solver, epsilon: float, xi: np.ndarray | None = None) -> dict:
    """One Theorem 1 case with absolute ε at state ξ (the scenario's initial state by default).

    ν is the backend's (``nu_source = "solver"``); a backend that reports none gets the
    ν estimated from the problem by bench.kkt (``"problem"``), so that (a)-(c) still run.
    """
    ocp = problem.ocp
    z0, P, cold = problem.start(xi)
    case: dict = {"backend": getattr(solver, "name", "?"), "scenario": problem.scenario.name,
                  "horizon": int(ocp.N), "epsilon": float(epsilon), "cq_fails": float(epsilon) == 0.0}

    r1 = guarded_solve(solver, problem.ocp, z0, P, Scalarization((1.0, 0.0)), cold)
    case.update(J1_star=_f(r1.J[0]), stage1=_solve_info(r1))
    if not (r1.success and np.isfinite(r1.J[0])):
        return _failed(case, [r1], "stage 1 failed")
    delta = float(r1.J[0]) + epsilon
    lo = Scalarization((0.0, 1.0), ((0, delta),))
    r2 = guarded_solve(solver, problem.ocp, z0, P, lo, Guess(r1.Z, r1.U))
    case.update(delta=delta, stage2=_solve_info(r2))
    if not np.all(np.isfinite(r2.U)) or not np.all(np.isfinite(r2.J)):
        return _failed(case, [r1, r2], "stage 2 returned no finite point")

    nu_solver = float(r2.nu[0]) if len(r2.nu) else None
    nu_problem = float(kkt_report(ocp, z0, P, lo, r2.U).nu[0])  # independent of the backend
    nu = nu_solver if nu_solver is not None else nu_problem
    alpha = nu / (1.0 + nu)
    ws = Scalarization((alpha, 1.0 - alpha))
    kkt_lo = kkt_report(ocp, z0, P, lo, r2.U, np.array([nu]))
    kkt_ws = kkt_report(ocp, z0, P, ws, r2.U)

    # WS multipliers are the LO ones scaled by (1 − α): J_W = (1 − α)(ᾱ J1 + J2).
    s = 1.0 - alpha
    warm = guarded_solve(solver, problem.ocp, z0, P, ws, Guess(r2.Z, r2.U, s * r2.lam_dyn, s * r2.lam_u, s * r2.lam_z))
    cold_ws = guarded_solve(solver, problem.ocp, z0, P, ws, cold)
    ws_at_lo = float(np.dot(ws.weights, r2.J))
    u_norm = max(float(np.linalg.norm(r2.U)), 1e-300)

    def gaps(r: SolveResult) -> dict:
        finite = bool(np.all(np.isfinite(r.U)) and np.all(np.isfinite(r.J)))
        rel = float(np.linalg.norm(r.U - r2.U) / u_norm) if finite else None
        j1 = float(r.J[0]) if finite else math.nan
        return {
            **_solve_info(r), "rel_dU": rel,
            "dJ1": _f(abs(j1 - r2.J[0])), "dJ2": _f(abs(r.J[1] - r2.J[1])) if finite else None,
            "same_point": rel is not None and rel <= SAME_POINT_RTOL,
            "violates_J1_bound": bool(finite and j1 > delta + VIOLATION_RTOL * max(1.0, abs(delta))),
            "ws_objective": _f(r.objective), "ws_objective_at_lo": _f(ws_at_lo),
            # Below the LO point's WS value: the LO point is only a local WS minimiser.
            "ws_lower_than_lo": bool(finite and r.objective < ws_at_lo - 1e-9 * max(1.0, abs(ws_at_lo))),
        }

    case.update(
        lo_status=[r1.status, r2.status], lo_success=bool(r1.success and r2.success),
        J1=float(r2.J[0]), J2=float(r2.J[1]), nu=nu, nu_solver=nu_solver, nu_problem=nu_problem,
        nu_source="solver" if nu_solver is not None else "problem", alpha=alpha,
        active=bool(nu > 0 and abs(r2.J[0] - delta) <= ACTIVE_RTOL * max(1.0, abs(delta))),
        kkt_lo=kkt_lo.worst, kkt_ws_at_lo=kkt_ws.worst, warm=gaps(warm), cold=gaps(cold_ws),
        all_success=bool(r1.success and r2.success and warm.success and cold_ws.success), failure=None,
    )
    return case


def _failed(case: dict, results: list[SolveResult], why: str) -> dict:
    """A case that stopped early: what ran is reported, the rest is None."""
    case.setdefault("delta", None)
    case.setdefault("stage2", None)
    case.update(lo_status=[r.status for r in results], lo_success=False, J1=None, J2=None, nu=None,
                nu_solver=None, nu_problem=None, nu_source=None, alpha=None, active=None, kkt_lo=None,
                kkt_ws_at_lo=None, warm=None, cold=None, all_success=False, failure=why)
    return case


def _g(x, fmt: str = ".3e") -> str:
    return "-" if x is None else format(x, fmt)


def _short(status: str, n: int = 100) -> str:
    """A status on one line, cut to n characters (a backend's exception text can be long)."""
    line = " ".join(status.split())
    return line if len(line) <= n else line[: n - 1] + "…"


def format_case(case: dict) -> str:
    """One line per case: backend, ε, which case, ν, α, KKT residual, warm and cold U gaps."""
    label = "no-CQ" if case["cq_fails"] else {True: "active", False: "inactive", None: "-"}[case["active"]]
    head = f"{case['backend']:<18} eps={case['epsilon']:<11.4g} {label:<8}"
    if case["failure"]:
        return f"{head} FAILED ({case['failure']}): {'; '.join(_short(s) for s in case['lo_status'])}"
    w, c = case["warm"], case["cold"]
    cold = "same point" if c["same_point"] else (
        f"elsewhere (J1>delta: {c['violates_J1_bound']}, WS lower: {c['ws_lower_than_lo']})")
    return (f"{head} nu={case['nu']:.6g} ({case['nu_source']}) alpha={case['alpha']:.6g} "
            f"kkt_ws@lo={_g(case['kkt_ws_at_lo'], '.1e')} warm dU={_g(w['rel_dU'], '.1e')} "
            f"cold dU={_g(c['rel_dU'], '.1e')} [{cold}] ok={case['all_success']}"
            + ("" if case["all_success"] else " (" + ", ".join(
                f"{k}: {_short(v, 40)}" for k, v in (("lo1", case["lo_status"][0]), ("lo2", case["lo_status"][1]),
                                                     ("warm", w["status"]), ("cold", c["status"]))) + ")"))


def cross_backend(problem: MOMPCProblem, configs: list[Configuration], epsilons: list[float] | None = None,
                  options: dict[str, dict] | None = None) -> tuple[list[dict], list[dict]]:
    """Theorem 1 cases for each configuration on one scenario, and the spread of ν per ε.

    ε by default from :func:`proof_epsilons` with the reference backend, so that every
    backend solves the same problems. ``options`` (by label) are added to each
    configuration's. Returns (cases, spread rows); a spread row holds
    ν and α of every backend (None where it failed or reports no ν) and
    ``nu_rel_spread`` = (max ν − min ν)/max ν over those that report one (None when all
    are below NU_ZERO: Case 2, where ``nu_abs_spread`` is the number to read).
    """
    options = options or {}
    solvers = {c.label: c.make(options.get(c.label)) for c in configs}
    if epsilons is None:
        epsilons = proof_epsilons(problem, reference().make())
    cases = [theorem1_case(problem, solvers[c.label], e) for c in configs for e in epsilons]
    return cases, nu_spread(cases)


def nu_spread(cases: list[dict]) -> list[dict]:
    """Per ε: ν, α and outcome of each backend, and the spread of ν and α among those that report ν."""
    rows = []
    for eps in sorted({c["epsilon"] for c in cases}):
        at = [c for c in cases if c["epsilon"] == eps]
        outcome = {c["backend"]: ("failed" if not c["lo_success"] else
                                  "no nu" if c["nu_solver"] is None else "ok") for c in at}
        nus = {c["backend"]: c["nu_solver"] for c in at if outcome[c["backend"]] == "ok"}
        vals = np.array(list(nus.values()), dtype=float)
        top = float(np.max(np.abs(vals))) if vals.size else None
        abs_spread = float(np.ptp(vals)) if vals.size else None
        rows.append({
            "epsilon": eps, "outcome": outcome, "nu": nus,
            "alpha": {b: v / (1 + v) for b, v in nus.items()},
            "n_reporting": int(vals.size), "nu_abs_spread": abs_spread,
            "nu_rel_spread": abs_spread / top if top is not None and top >= NU_ZERO else None,
            "alpha_abs_spread": float(np.ptp(vals / (1 + vals))) if vals.size else None,
        })
    return rows


def format_spread(rows: list[dict]) -> str:
    """One line per ε: the relative spread of ν across backends and each backend's outcome."""
    lines = []
    for r in rows:
        outs = ", ".join(f"{b}: {r['nu'][b]:.6g}" if o == "ok" else f"{b}: {o}" for b, o in r["outcome"].items())
        lines.append(f"eps={r['epsilon']:<11.4g} nu rel spread={_g(r['nu_rel_spread'], '.2e')} "
                     f"(abs {_g(r['nu_abs_spread'], '.2e')}, alpha abs {_g(r['alpha_abs_spread'], '.2e')}, "
                     f"{r['n_reporting']} reporting)  {outs}")
    return "\n".join(lines)
