"""Weight presets of Section VI and the two convention presets (docs/paper.md).

State ξ = (x, y, ψ, u, v, r, s), input ω = (F_u, F_v, F_r, v_s) (docs/paper.md, item 6).
"""

from __future__ import annotations

from dataclasses import dataclass

STATE_NAMES = ("x", "y", "psi", "u", "v", "r", "s")
INPUT_NAMES = ("Fu", "Fv", "Fr", "vs")


@dataclass(frozen=True)
class Weights:
    """Diagonals of Q_i, P_i (7 entries) and R_i (4 entries) of (13a)-(13b)."""

    Q1: tuple[float, ...]
    Q2: tuple[float, ...]
    P1: tuple[float, ...]
    P2: tuple[float, ...]
    R1: tuple[float, ...]
    R2: tuple[float, ...]


_R = (1e-3, 1e-3, 1e-3, 1e-3)

WEIGHT_PRESETS: dict[str, Weights] = {
    # Section VI-A (WS-MOMPC).
    "paper-ws": Weights(
        Q1=(1e5, 1e5, 1e2, 0.1, 0.1, 0.1, 0.1),
        Q2=(1.0, 1.0, 1.0, 1e3, 0.1, 0.1, 0.1),
        P1=(100.0, 100.0, 10.0, 1e-3, 1e-3, 1e-3, 1e-3),
        P2=(0.1, 0.1, 0.1, 100.0, 1e-3, 1e-3, 1e-3),
        R1=_R,
        R2=_R,
    ),
    # Section VI-B (LO-MOMPC).
    "paper-lo": Weights(
        Q1=(1e5, 1e5, 1e3, 1e3, 1e-3, 1e-3, 1e-3),
        Q2=(1e4, 1e4, 1e2, 1e3, 1e-3, 1e-3, 1e3),
        P1=(100.0, 100.0, 10.0, 100.0, 1e-3, 1e-3, 1e-3),
        P2=(100.0, 100.0, 10.0, 100.0, 1e-3, 1e-3, 1e2),
        R1=_R,
        R2=_R,
    ),
}

DEFAULT_WEIGHTS = {"ws": "paper-ws", "lo": "paper-lo"}


@dataclass(frozen=True)
class Conventions:
    """The switches on which the paper's text and the authors' code differ.

    integrator       "rk4" | "euler"                 the discretisation h (docs/paper.md, item 3)
    input_reference  "none" | "feedforward"          penalise ‖ω‖_R (text) or ‖ω − ω_ref‖_R (code)
    stage_range      "0..N-1" | "1..N"               which predicted states carry the stage cost
    speed_reference  "restart" | "clock"             s_r,0 = s(t) at every step, or s_r on its own clock
    vs_min, vs_max   bounds on the path speed        (16); forward motion needs vs_min ≥ 0
    path_dynamics    "first-order" | "second-order"  ṡ = v_s (10), or s̈ = v_s (39) with ṡ a state
    feedforward      "full" | "code"                 ω_ref of input_reference = "feedforward": every term
                                                     of (37), or the code's reduced form (problems/manifold.py)
    """

    integrator: str
    input_reference: str
    stage_range: str
    speed_reference: str
    vs_min: float
    vs_max: float
    path_dynamics: str = "first-order"
    feedforward: str = "full"


CONVENTION_PRESETS: dict[str, Conventions] = {
    "paper": Conventions("rk4", "none", "0..N-1", "restart", 0.0, 2.0),
    "authors": Conventions("euler", "feedforward", "1..N", "restart", -100.0, 100.0, feedforward="code"),
}

SWITCH_CHOICES: dict[str, tuple[str, ...]] = {
    "integrator": ("rk4", "euler"),
    "input_reference": ("none", "feedforward"),
    "stage_range": ("0..N-1", "1..N"),
    "speed_reference": ("restart", "clock"),
    "path_dynamics": ("first-order", "second-order"),
    "feedforward": ("full", "code"),
}

FORCE_MAX = (500.0, 500.0, 500.0)  # Section VI: F_u,max = F_v,max = 500 N, F_r,max = 500 N·m
# Bound on the path acceleration s̈ under (39); not in the paper: a choice, overridable.
SDDOT_MAX = 2.0

# Section V (the convergent formulations): keys of docs/section5.md.
COORDINATES = ("plant", "error")  # the OCP state: ξ itself, or the error coordinates (33)-(34)
# Π̃ = {ξ̃ = 0}, {ξ̃ = 0, ṡ = 0} (on the manifold at rest), a box around 0, the LQR ellipsoid
# {ξ̃ᵀPξ̃ ≤ c} with the terminal cost P (problems/terminal.py), or no terminal constraint
TERMINAL_SETS = ("origin", "rest", "box", "lqr", "none")
ALPHA_RULES = ("logistic", "subproblem")  # WS weight: (15) alone, or the α-subproblem (28) around it
EPSILON_RULES = ("fixed", "theorem3")  # LO ε: (20) as given, or Theorem 3's rule
# Q_ε = q_eps · Q1 on the error state (Theorem 3 needs Q1 > Q_ε > 0); a choice, overridable.
Q_EPS = 0.1
ERROR_STATE_NAMES = ("x_err", "y_err", "psi_err", "u_err", "v_err", "r_err", "s", "sdot")
