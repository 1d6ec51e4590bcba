"""The plain MOMPC path-following problem (11)-(13) compiled into the stage-wise :class:`OCP`.

Path dynamics (10), ṡ = v_s (the default): OCP state z = (x, y, ψ, u, v, r, s, v_s⁻),
the augmented state ξ of (11) plus the path speed v_s applied in the previous stage.
The extra entry is an exact reformulation: it lets the terminal reference
ξ_p,N = col(p_x(s_N, v_s,N−1), s_N), and the stage references of the ``1..N``
convention, depend on the previous input while every function stays stage-local
(block-banded Hessian).

Path dynamics (39), s̈ = v_s (``path_dynamics = "second-order"``): ṡ is a state,
z = ξ = (x, y, ψ, u, v, r, s, ṡ), the path input is s̈, the references use the
state ṡ, and forward motion vs_min ≤ ṡ ≤ vs_max is a state bound.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from problems.integrators import INTEGRATORS
from problems.manifold import input_feedforward, path_reference, speed_rate
from problems.ocp import OCP, Objective
from problems.presets import INPUT_NAMES, STATE_NAMES
from problems.problem import NREF, NU, MOMPCProblem, augmented_ode, problem_parts, second_order, state_error, state_size
from problems.scenario import Scenario


def build_plain_problem(scenario: Scenario) -> MOMPCProblem:
    """Compile a ``coordinates = "plant"`` scenario into its OCP."""
    conv = scenario.conventions
    N, dt, path, W = scenario.horizon, scenario.dt, scenario.path, scenario.weights
    second = second_order(scenario)
    ode = augmented_ode(scenario)
    s_sym = ca.SX.sym("s")
    sdot_r = ca.Function("sdot_r", [s_sym], [speed_rate(path, s_sym, scenario.u_ref)])
    n_xi = state_size(scenario)
    nx = n_xi if second else n_xi + 1
    z = ca.SX.sym("z", nx)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", 2)
    xi = z[:n_xi]
    xi_next = INTEGRATORS[conv.integrator](ode, xi, u, dt)
    if second:
        z_next = xi_next
        # The path speed of every reference is the state ṡ; the path input is s̈.
        sdot_stage = sdot_terminal = xi[7]
        sddot = u[3]
    else:
        z_next = ca.vertcat(xi_next, u[3])
        # J1's reference pairs ξ_k with v_s,k (0..N-1) or v_s,k−1 (1..N); ξ_N with v_s,N−1 (docs/paper.md, item 6).
        sdot_stage = u[3] if conv.stage_range == "0..N-1" else z[n_xi]
        sdot_terminal = z[n_xi]
        sddot = 0
    dynamics = ca.Function("F", [z, u], [z_next], ["z", "u"], ["z_next"])

    def input_error(s: ca.SX, sdot: ca.SX, s_accel: ca.SX, path_input: ca.SX) -> ca.SX:
        if conv.input_reference == "none":
            return u
        tau_ref = input_feedforward(conv.feedforward, scenario.vehicle, path, s, sdot, s_accel)
        return u - ca.vertcat(tau_ref, path_input)

    s = xi[6]
    # Where ω_k's feed-forward reference is taken: at the state it starts from (0..N-1), or, when
    # ω_k is paired with the state ξ_k+1 it produced (1..N), there: s_k+1 from the dynamics and
    # s_r,k+1 = s_r,k + dt ṡ_r,k from the speed-reference recursion, both exact and stage-local.
    if conv.stage_range == "1..N":
        s_in, sdot_in = xi_next[6], (xi_next[7] if second else u[3])
        sr_in = p[0] + dt * p[1]
        sdr_in = sdot_r(sr_in)
    else:
        s_in, sdot_in = s, (xi[7] if second else u[3])
        sr_in, sdr_in = p[0], p[1]
    # J1 (13a): ξ_p from the predicted s; the path input is its own reference (not penalised).
    r1 = ca.vertcat(state_error(xi, path_reference(path, s, sdot_stage)), input_error(s_in, sdot_in, sddot, u[3]))
    r1_N = state_error(xi, path_reference(path, s, sdot_terminal))
    # J2 (13b): ξ_t from the speed assignment s_r, ṡ_r (at constant ṡ_r: s̈_r = 0).
    r2 = ca.vertcat(state_error(xi, path_reference(path, p[0], p[1])),
                    input_error(sr_in, sdr_in, 0, 0 if second else sdr_in))
    r2_N = state_error(xi, path_reference(path, p[0], p[1]))

    def weights(Q, R, P) -> tuple[np.ndarray, np.ndarray]:
        stage = np.tile(np.concatenate([Q, R]), (N, 1))
        terminal = np.asarray(P, dtype=float)
        if conv.stage_range == "1..N":
            stage[0, :NREF] = 0.0  # ξ_0 is fixed: its stage term drops, ξ_N carries Q as well as P
            terminal = terminal + np.asarray(Q)
        return stage, terminal

    objectives = []
    for name, r, rN, (Q, R, P) in (("J1", r1, r1_N, (W.Q1, W.R1, W.P1)), ("J2", r2, r2_N, (W.Q2, W.R2, W.P2))):
        stage_w, term_w = weights(Q, R, P)
        objectives.append(Objective(
            name,
            ca.Function(f"r_{name}", [z, u, p], [r], ["z", "u", "p"], ["r"]),
            stage_w,
            ca.Function(f"rN_{name}", [z, p], [rN], ["z", "p"], ["r"]),
            term_w,
        ))

    fmax = np.asarray(scenario.force_max)
    lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
    if second:
        lbu = np.concatenate([-fmax, [-scenario.sddot_max]])
        ubu = np.concatenate([fmax, [scenario.sddot_max]])
        lbx[7], ubx[7] = conv.vs_min, conv.vs_max  # forward motion ṡ ≥ 0 as a state bound
        names = STATE_NAMES + ("sdot",), INPUT_NAMES[:3] + ("sddot",)
    else:
        lbu = np.concatenate([-fmax, [conv.vs_min]])
        ubu = np.concatenate([fmax, [conv.vs_max]])
        names = STATE_NAMES + ("vs_prev",), INPUT_NAMES
    ocp = OCP(
        N=N, dynamics=dynamics, objectives=tuple(objectives), lbu=lbu, ubu=ubu,
        lbx=lbx, ubx=ubx, np_stage=2, state_names=names[0], input_names=names[1],
    )

    return MOMPCProblem(scenario, ocp, *problem_parts(scenario))


