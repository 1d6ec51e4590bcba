"""Closed-loop checks of the conclusions of Theorems 2 and 3 (Section V).

Theorem 2 (WS with the terminal constraint (27) and the α-subproblem (28)): the
optimal value J_W* = α* J1 + (1 − α*) J2 is non-increasing along the closed loop.
Theorem 3 (LO with (30) and its ε rule): J1 of the applied plan is non-increasing
(the proof's ΔJ1 compares J1(Ũ*) at successive instants; J1* of stage 1 is checked
too). Both: the error state ξ̃ → 0.

An increase counts as a violation when it exceeds ``rtol · max(1, |J_prev|)``
(bench.metrics.monotonicity, MONOTONE_RTOL = 1e-6 by default); every violation is counted and the largest is
reported, none is suppressed. Failed steps (NaN values) are skipped: a value is
compared with the last finite one before it, and the skipped steps are counted.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bench.closed_loop import STATE_COLUMNS, ClosedLoopLog
from bench.metrics import MONOTONE_RTOL, monotonicity


def error_norms(log: ClosedLoopLog) -> np.ndarray:
    """‖ξ̃‖ (the six error coordinates (33)-(34)) at every logged state."""
    pb = log.problem
    xs = np.column_stack([log.column(c) for c in STATE_COLUMNS])
    return np.array([np.linalg.norm(pb.error_state(x)) if np.all(np.isfinite(x)) else np.nan for x in xs])


def _tail(e: np.ndarray) -> dict[str, float]:
    n = max(1, len(e) // 10)
    return {"error_initial": float(e[0]), "error_final": float(e[-1]),
            "error_max_last_10pct": float(np.nanmax(e[-n:]))}


def theorem2_check(log: ClosedLoopLog, rtol: float = MONOTONE_RTOL) -> dict[str, Any]:
    """Theorem 2: J_W* = α J1 + (1 − α) J2 of the applied plans non-increasing; ξ̃ → 0."""
    a = log.column("alpha")[:-1]
    J_W = a * log.column("J1")[:-1] + (1.0 - a) * log.column("J2")[:-1]
    out = {"J_W": monotonicity(J_W, rtol).as_dict(), **_tail(error_norms(log)), **_steps(log)}
    if any("ctrl_J_alpha" in r for r in log.rows):
        # The proof's chain J_W*(t) ≤ J_α(t) ≤ J_W*(t−1): which link breaks. J_α(t) > J_W*(t−1) is the
        # shifted sequence Ũ⁰ costing more than the previous optimum (Assumption 3 failing along the loop).
        J_alpha = log.column("ctrl_J_alpha")[:-1]
        out["shift_exceeds_previous"] = _exceed(J_alpha[1:], J_W[:-1], rtol)
        out["optimum_exceeds_J_alpha"] = _exceed(J_W, J_alpha, rtol)
        out["alpha_subproblem_infeasible"] = int(np.sum(log.column("ctrl_alpha_feasible")[:-1] == 0))
        out["max_shift_terminal_error"] = float(np.nanmax(log.column("ctrl_shift_terminal_error")))
    return out


def _exceed(a: np.ndarray, b: np.ndarray, rtol: float) -> int:
    """How many finite pairs have a > b + rtol · max(1, |b|)."""
    ok = np.isfinite(a) & np.isfinite(b)
    return int(np.sum(a[ok] > b[ok] + rtol * np.maximum(1.0, np.abs(b[ok]))))


def theorem3_check(log: ClosedLoopLog, rtol: float = MONOTONE_RTOL) -> dict[str, Any]:
    """Theorem 3: J1 of the applied plans (and J1* of stage 1) non-increasing; ξ̃ → 0."""
    J1 = log.column("J1")[:-1]
    out = {"J1": monotonicity(J1, rtol).as_dict(),
           "J1_star": monotonicity(log.column("J1_star")[:-1], rtol).as_dict(),
           **_tail(error_norms(log)), **_steps(log)}
    if any("ctrl_J1_shift" in r for r in log.rows):
        # The proof's chain J1(t) ≤ J1*(t) + ε ≤ J1(Ũ⁰) + ε ≤ J1(t−1) − ξ̃ᵀQ_εξ̃: J1(Ũ⁰) > J1(t−1) is the
        # shifted sequence costing more than the previous plan (Assumption 4 failing along the loop).
        out["shift_exceeds_previous"] = _exceed(log.column("ctrl_J1_shift")[:-1][1:], J1[:-1], rtol)
        out["max_shift_terminal_error"] = float(np.nanmax(log.column("ctrl_shift_terminal_error")))
        out["epsilon_clamped"] = int(np.sum(log.column("ctrl_epsilon_raw")[:-1] < 0))
        out["stage2_failed"] = int(np.sum(log.column("ctrl_stage2_success")[:-1] == 0))
    return out


def _steps(log: ClosedLoopLog) -> dict[str, int]:
    ok = log.column("success")[:-1]
    return {"steps": len(ok), "failed_steps": int(np.sum(ok == 0))}
