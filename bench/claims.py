"""The claims of Section VI as measurements on closed-loop logs (docs/paper.md, "Claims of Section VI").

Every threshold is stated here and printed next to each verdict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.closed_loop import ClosedLoopLog
from bench.metrics import BOUND_TOL, CONVERGED_M, MONOTONE_RTOL, SURGE_TOL_MPS, monotonicity

PERPENDICULAR_DEG = 60.0  # "almost perpendicular": approach angle at least this [deg]
APPROACH_WINDOW_S = 1.0  # the "early on" window for the approach angle [s]
MOVING_MPS = 0.05  # samples slower than this have no meaningful course [m/s]


def approach_angle_deg(log: ClosedLoopLog) -> float:
    """Mean angle between the velocity and the path tangent at p(s) over the first second."""
    angles = []
    for r in log.rows:
        if r["t"] > APPROACH_WINDOW_S:
            break
        vx = r["u"] * np.cos(r["psi"]) - r["v"] * np.sin(r["psi"])
        vy = r["u"] * np.sin(r["psi"]) + r["v"] * np.cos(r["psi"])
        if np.hypot(vx, vy) < MOVING_MPS:
            continue
        d = np.arctan2(vy, vx) - log.problem.path_heading(r["s"])
        angles.append(abs(np.degrees(np.arctan2(np.sin(d), np.cos(d)))))
    return float(np.mean(angles)) if angles else float("nan")


def bound_violation(log: ClosedLoopLog) -> float:
    """Largest violation of an input bound by an applied input, relative to max(1, |bound|)."""
    ocp = log.problem.ocp
    U = np.array([[r["Fu"], r["Fv"], r["Fr"], r["vs"]] for r in log.rows[:-1]])
    over = (U - ocp.ubu) / np.maximum(1.0, np.abs(ocp.ubu))
    under = (ocp.lbu - U) / np.maximum(1.0, np.abs(ocp.lbu))
    return float(max(0.0, np.max(over), np.max(under)))


@dataclass
class Claim:
    claim: str
    conventions: str
    measured: str
    criterion: str
    holds: bool
    # The preset and the switches changed from it (bench/reproduce.py, variant_name); the preset itself if None.
    variant: str | None = None

    def row(self) -> dict:
        """A claims.csv row (without the solver column): claim, conventions, variant, measured, criterion, holds."""
        return {"claim": self.claim, "conventions": self.conventions, "variant": self.variant or self.conventions,
                "measured": self.measured, "criterion": self.criterion, "holds": self.holds}


def ws_claims(logs: dict[float, ClosedLoopLog], conventions: str) -> list[Claim]:
    """The WS claims of Section VI-A from one run per β (β = 1 among them)."""
    betas = sorted(logs)
    metrics = {b: logs[b].metrics() for b in betas}
    conv = {b: metrics[b]["convergence_time_s"] for b in betas}
    angles = {b: approach_angle_deg(logs[b]) for b in betas}
    fmt_t = lambda t: "never" if t is None else f"{t:.1f} s"
    b1 = logs[1.0]
    surge = metrics[1.0]["mean_surge_last_5s"]
    u_ref = b1.problem.scenario.u_ref
    viol = bound_violation(b1)
    times = [conv[b] for b in betas]
    iae = [metrics[b]["integrated_path_error"] for b in betas]
    faster = all(a > b for a, b in zip(iae, iae[1:]))
    return [
        Claim("WS: converges to the path for all three β", conventions,
              ", ".join(f"β={b:g}: {fmt_t(conv[b])}" for b in betas),
              f"path error stays < {CONVERGED_M} m", all(t is not None for t in times)),
        Claim("WS: early on, the vehicle heads almost perpendicular to the path", conventions,
              ", ".join(f"β={b:g}: {angles[b]:.0f}°" for b in betas),
              f"mean angle(velocity, tangent) over the first {APPROACH_WINDOW_S:g} s ≥ {PERPENDICULAR_DEG:g}°",
              all(a >= PERPENDICULAR_DEG for a in angles.values())),
        Claim("WS: larger β converges faster", conventions,
              "∫ path error dt = " + ", ".join(f"{v:.4f}" for v in iae) + " m·s; convergence at "
              + ", ".join(fmt_t(t) for t in times) + f" (β = {', '.join(f'{b:g}' for b in betas)})",
              "∫ path error dt strictly decreasing in β", faster),
        Claim("WS (β = 1): surge settles at u_r", conventions, f"mean surge over the last 5 s = {surge:.3f} m/s",
              f"|ū − u_r| ≤ {SURGE_TOL_MPS} m/s, u_r = {u_ref:g}", abs(surge - u_ref) <= SURGE_TOL_MPS),
        Claim("WS (β = 1): thrusts and v_s within their bounds", conventions, f"largest violation {viol:.2e}",
              f"≤ {BOUND_TOL:g} relative to max(1, |bound|)", viol <= BOUND_TOL),
    ]


def lo_claims(log: ClosedLoopLog, conventions: str) -> list[Claim]:
    """The LO claims of Section VI-B."""
    m = log.metrics()
    t_conv = m["convergence_time_s"]
    angle = approach_angle_deg(log)
    surge = m["mean_surge_last_5s"]
    u_ref = log.problem.scenario.u_ref
    mono = monotonicity(log.column("J1_star")[:-1])
    n_inc, worst = mono.violations, mono.largest_relative_increase
    J2 = log.column("J2")[:-1]
    k_max = int(np.nanargmax(J2))
    rises_then_falls = 0 < k_max < len(J2) - 1 and J2[k_max] > J2[0] and J2[-1] < J2[k_max]
    return [
        Claim("LO: converges to the path", conventions, "never" if t_conv is None else f"{t_conv:.1f} s",
              f"path error stays < {CONVERGED_M} m", t_conv is not None),
        Claim("LO: early on, the vehicle heads almost perpendicular to the path", conventions, f"{angle:.0f}°",
              f"mean angle over the first {APPROACH_WINDOW_S:g} s ≥ {PERPENDICULAR_DEG:g}°", angle >= PERPENDICULAR_DEG),
        Claim("LO: surge settles at u_r", conventions, f"mean surge over the last 5 s = {surge:.3f} m/s",
              f"|ū − u_r| ≤ {SURGE_TOL_MPS} m/s, u_r = {u_ref:g}", abs(surge - u_ref) <= SURGE_TOL_MPS),
        Claim("LO: J1* decreases monotonically", conventions,
              f"{n_inc} increases in {len(J2) - 1} steps" + (f", largest +{100 * worst:.2g}%" if n_inc else ""),
              f"no step with J1*_k+1 > J1*_k + {MONOTONE_RTOL:g}·max(1, |J1*_k|)", n_inc == 0),
        Claim("LO: J2* rises first, then falls", conventions,
              f"J2*(0) = {J2[0]:.4g}, max {J2[k_max]:.4g} at t = {log.rows[k_max]['t']:.1f} s, J2*(end) = {J2[-1]:.3g}",
              "maximum after t = 0 and above J2*(0), and the final value below it", bool(rises_then_falls)),
    ]
