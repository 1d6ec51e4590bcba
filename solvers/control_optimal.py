"""python-control's ``control.optimal.solve_ocp`` on the same discrete-time problem: single shooting, scipy.

The plant is a ``control.NonlinearIOSystem`` in discrete time whose update is the OCP's h, the
input the OCP's u. python-control calls the costs and constraints as f(x, u), without the
time, while the OCP's stage data vary along the horizon (p_k, the stage weights W_i,k); so the
system's state is x = (z, k, q_j…): the OCP's z, a stage clock k (k_0 = 0, k_{+1} = k + 1) from
which the costs read p_k and W_i,k, and for LO stage 2 one accumulated cost per bounded
objective (q_j,0 = 0, q_j,k+1 = q_j,k + ℓ_j(z_k, u_k, p_k)). The clock and q are exact
additions: they change no trajectory and no cost.

* **Costs**: ``integral_cost(x, u)`` = Σ_i c_i ℓ_i(z, u, p_k) with the weights of stage k,
  ``terminal_cost(x, u)`` = Σ_i c_i V_i(z_N, p_N).
* **Constraints**: the input box is python-control's ``input_range_constraint`` (a trajectory
  constraint, at every time point); finite state bounds a trajectory ``NonlinearConstraint``
  on z_1 … z_{N−1} (constant at k = 0 and k = N, where z_0 is fixed and the terminal set holds);
  the terminal set a terminal constraint (equalities and inequalities apart); LO stage 2's
  J_j ≤ δ_j the terminal ``NonlinearConstraint`` q_j,N + V_j(z_N, p_N) ≤ δ_j — exact.
* **Solver**: ``scipy.optimize.minimize`` (SLSQP by default, or trust-constr) over the inputs at
  the N + 1 time points (python-control's discrete-time shooting also takes an input at t_N,
  which nothing depends on), every derivative by scipy's finite differences (python-control
  passes none): this is what makes it slow. The differences take relative steps
  (``jac="2-point"``: h = √ε·max(1, |u_i|)), not SLSQP's default absolute step √ε. With the
  absolute step, paper-lo's first 5 closed-loop steps (objectives ~3e4-8e4) ended 4 LO stage 2
  solves in SLSQP's "Positive directional derivative for linesearch" with J_1 above δ by 3e-4 …
  5e-3 (the objective within 1.5e-7 of IPOPT's): 4 of 5 steps failed. With relative steps every
  stage 2 of those steps converges (J_1 − δ ≤ 7e-4, objective within 1.6e-6 of IPOPT's), and
  2 of the 5 LO stage 1 solves end in that message instead, within 1e-5 of IPOPT's objective:
  SLSQP's line search at its optimum to finite-difference precision (a restart from there ends
  the same way at once), reported as the failure scipy calls it.
* **Warm start**: the guess's inputs (``initial_guess``); python-control has no multipliers to
  start from. **Multipliers**: none (single shooting through scipy gives no dynamics or bound
  multipliers). SLSQP's QP multiplier of J_1 ≤ δ at its last iterate is in the stats
  (``slsqp_nu``), not in ``nu``: it is within about 1e-3 of the exact ν (finite-difference
  gradients), so Theorem 1 takes the ν estimated from the problem (bench/kkt.py) instead.
* **Tolerance**: SLSQP's ftol is absolute (on the change of the objective and on its
  optimality measures), and the objectives range from 1e-3 (LO stage 1 near the path) to 1e5
  (WS far from it). The option ``ftol`` is relative: a pass runs at ftol·max(1, |f|), f the
  objective where it starts; when a pass ends below a tenth of that (a cold start far from the
  optimum), it is run again from where it ended, at most ``MAX_PASSES`` times (stat ``passes``).
* **Accuracy** (``agreement_tol = 1e-3``): the gradients are finite differences (scipy's
  default step) and SLSQP stops on a small change of the objective, which also happens while it
  is still creeping along a badly scaled direction (forces of 1e2 N against path speeds of
  1 m/s). Against IPOPT at tol 1e-10, the relative objective gap was 1e-9 to 5e-6 on every
  built-in scenario at N = 4 (WS, LO stage 1 and 2, cold and warm) and 1e-9 to 6e-7 at the
  states of every 20th step of the paper-ws closed loop (N = 10); at those of paper-lo one
  LO stage-1 cold start of 36 solves stopped at 9e-4 (the rest within 1e-6). The KKT residual
  computed from the problem is 1e-6 to 1e-1: the objective is flat along some inputs, which
  finite differences do not resolve. A smaller ftol makes SLSQP end more often in "Positive
  directional derivative for linesearch" (success False), not nearer the optimum.

python-control warns when scipy fails and prints a summary unless told not to; both are off.
"""

from __future__ import annotations

import contextlib
import sys
import time
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from problems.ocp import OCP, Guess, Scalarization
from problems.validate import choice, integer, tolerance
from solvers.compiled import Compiled, per_ocp
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, Stat, register
from solvers.result import SolveResult


@dataclass(frozen=True)
class ControlOptimalOptions(Options):
    method: str = option("SLSQP", lambda k, v: choice(k, v, ("SLSQP", "trust-constr")),
                         "scipy.optimize.minimize method (trust-constr does not converge here within max_iter)")
    ftol: float = option(5e-10, tolerance,
                         "relative: SLSQP's ftol (absolute, on the objective's change and its optimality measures; "
                         "trust-constr: gtol and xtol) is ftol·max(1, |f|), f the objective where a pass starts")
    max_iter: int = option(500, lambda k, v: integer(k, v, 1, 100_000), "scipy's maxiter")


@contextlib.contextmanager
def _quiet():
    """python-control's warnings off, any print to stderr (stdout carries the CLI's JSON)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with contextlib.redirect_stdout(sys.stderr):
            yield


class _Functions:
    """Numeric stage functions of one OCP (no reference to it: per_ocp's values must not hold it)."""

    def __init__(self, ocp: OCP) -> None:
        nx, nu, n_p = ocp.nx, ocp.nu, ocp.np_stage
        z, u, p = ca.SX.sym("z", nx), ca.SX.sym("u", nu), ca.SX.sym("p", n_p)
        ws = [ca.SX.sym(f"w{i}", ob.stage_weight.shape[1]) for i, ob in enumerate(ocp.objectives)]
        stage, term = [], []
        for ob, w in zip(ocp.objectives, ws):
            r = ob.stage_residual(z, u, p)
            stage.append(ca.dot(w * r, r))
            rN = ob.terminal_residual(z, p)
            term.append(ca.dot(ca.DM(ob.terminal_weight) * rN, rN))
        self.nobj = len(ocp.objectives)
        # (z, u, p, w_1 … w_n) -> (h(z, u), ℓ_1 … ℓ_n);  (z, p) -> (V_1 … V_n)
        self.step = Compiled("co_step", [z, u, p, *ws], [ocp.dynamics(z, u), ca.vertcat(*stage)])
        self.terminal = Compiled("co_terminal", [z, p], [ca.vertcat(*term)])
        self.weights = [np.asarray(ob.stage_weight, dtype=float) for ob in ocp.objectives]
        self.N, self.nx, self.nu = ocp.N, nx, nu
        self.lbu, self.ubu = np.asarray(ocp.lbu, float), np.asarray(ocp.ubu, float)
        self.lbx, self.ubx = np.asarray(ocp.lbx, float), np.asarray(ocp.ubx, float)
        self.lbN, self.ubN = (np.asarray(b, float) for b in ocp.terminal_bounds)
        self.dt = getattr(ocp, "dt", None)  # the OCP carries no dt: h is already the sampled map


def _io(fun: ca.Function) -> tuple[list, list]:
    """Symbolic inputs and outputs of a CasADi function, for Compiled."""
    args = [ca.SX.sym(f"a{i}", fun.size1_in(i), fun.size2_in(i)) for i in range(fun.n_in())]
    return args, fun.call(args)


MAX_PASSES = 3  # SLSQP runs per solve at most (ftol rescaled to the objective reached)


class ControlOptimalSolver:
    def __init__(self, name: str, options: ControlOptimalOptions) -> None:
        self.name = name
        self.options = options.as_dict()

    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        with _quiet():
            import control as ct
            import control.optimal as opt
            from scipy.optimize import NonlinearConstraint
        f = per_ocp(ocp, "control-optimal", lambda: _Functions(ocp))
        N, nx, nu, nobj = f.N, f.nx, f.nu, f.nobj
        o = self.options
        bounded = [j for j, _ in scal.bounds]
        nq = len(bounded)
        c = np.asarray(scal.weights, dtype=float)
        P = np.asarray(P, dtype=float)
        W = f.weights
        ik = nx  # the clock's index in x

        # The stage costs of the last rollout, by stage: python-control calls the costs on the states and
        # inputs it has just simulated, so update() computes them once (checked against x and u).
        last: dict[int, tuple] = {}

        def step(x, u):
            k = min(max(int(x[ik] + 0.5), 0), N - 1)
            key = x.tobytes() + u.tobytes()
            hit = last.get(k)
            if hit is not None and hit[0] == key:
                return k, hit[1], hit[2]
            z_next, costs = f.step(x[:nx], u, P[k], *(w[k] for w in W))
            last[k] = (key, z_next.ravel(), costs.ravel())
            return k, last[k][1], last[k][2]

        def update(t, x, u, params=None):
            k, z_next, costs = step(x, u)
            out = np.empty(nx + 1 + nq)
            out[:nx] = z_next
            out[ik] = x[ik] + 1.0
            for m, j in enumerate(bounded):
                out[nx + 1 + m] = x[nx + 1 + m] + costs[j]
            return out

        def integral_cost(x, u):
            return float(c @ step(x, u)[2])

        def terminal_cost(x, u):
            return float(c @ f.terminal(x[:nx], P[N])[0].ravel())

        dt = f.dt if f.dt else True
        sys_ = ct.NonlinearIOSystem(update, None, inputs=nu, states=nx + 1 + nq, dt=dt, name="ocp")
        timepts = np.arange(N + 1) * (1.0 if dt is True else float(dt))

        trajectory, terminal_constraints = [], []
        # Relative finite-difference steps, h = √ε·max(1, |u|) per input: SLSQP's default is an absolute
        # step of √ε, which for forces of ~1e2 N is relative 1e-10, so that the rounding of objectives of
        # ~1e4-1e5 (far from the path) leaves gradient errors of ~1e-3 (see the module docstring).
        minimize_kwargs: dict = {"jac": "2-point"}
        trajectory.append(opt.input_range_constraint(sys_, f.lbu, f.ubu))
        finite = np.isfinite(f.lbx) | np.isfinite(f.ubx)
        if finite.any():
            lo, hi = f.lbx[finite], f.ubx[finite]  # a value strictly inside, for the stages without the bound
            mid = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi),
                           np.where(np.isfinite(lo), lo + 1.0, hi - 1.0))

            def state_bounds(x, u):  # z_1 … z_{N−1}; z_0 is fixed, z_N is the terminal set's
                k = int(round(x[ik]))
                return x[:nx][finite] if 1 <= k <= N - 1 else mid

            trajectory.append(NonlinearConstraint(state_bounds, f.lbx[finite], f.ubx[finite]))
        fin_N = np.isfinite(f.lbN) | np.isfinite(f.ubN)
        eq_N = fin_N & (f.lbN == f.ubN)
        ineq_N = fin_N & ~eq_N
        if eq_N.any():
            terminal_constraints.append(NonlinearConstraint(lambda x, u: x[:nx][eq_N], f.lbN[eq_N], f.ubN[eq_N]))
        if ineq_N.any():
            terminal_constraints.append(NonlinearConstraint(lambda x, u: x[:nx][ineq_N], f.lbN[ineq_N], f.ubN[ineq_N]))
        g = getattr(ocp, "terminal_inequality", None)
        if g is not None:  # g_N(z_N, p_N) ≤ 0
            gN = Compiled("co_terminal_inequality", *_io(g))
            terminal_constraints.append(NonlinearConstraint(lambda x, u: gN(x[:nx], P[N])[0].ravel(),
                                                            -np.inf, np.zeros(g.size1_out(0))))
        if nq:  # J_j = q_j,N + V_j(z_N, p_N) ≤ δ_j, last (ν is read from the last multipliers)
            def objective_bounds(x, u):
                V = f.terminal(x[:nx], P[N])[0].ravel()
                return np.array([x[nx + 1 + m] + V[j] for m, j in enumerate(bounded)])

            deltas = np.array([d for _, d in scal.bounds])
            terminal_constraints.append(NonlinearConstraint(objective_bounds, -np.inf, deltas))

        started = time.perf_counter()
        timed_out = [False]
        if o["time_limit"] > 0:
            def callback(*args):
                if time.perf_counter() - started > o["time_limit"]:
                    timed_out[0] = True
                    raise StopIteration

            minimize_kwargs["callback"] = callback

        def objective(U: np.ndarray) -> float:
            value = float(np.dot(c, ocp.evaluate(ocp.rollout(x0, U), U, P)))
            return value if np.isfinite(value) else 1.0

        X0 = np.concatenate([np.asarray(x0, dtype=float), [0.0], np.zeros(nq)])
        U = np.asarray(guess.U, dtype=float)
        # SLSQP's ftol is absolute: it is ftol·max(1, |f|) at the start of a pass, and a pass that ends at an
        # objective far below its start is run again from there (objectives range from 1e-3 near the path to 1e5).
        scale = max(1.0, abs(objective(U)))
        counts = np.zeros(3)
        iterations, passes = 0, 0
        while True:
            ftol = o["ftol"] * scale
            options = {"maxiter": o["max_iter"]}
            options.update({"ftol": ftol} if o["method"] == "SLSQP" else {"gtol": ftol, "xtol": ftol})
            try:
                with _quiet():
                    res = opt.solve_ocp(
                        sys_, timepts, X0, integral_cost, trajectory_constraints=trajectory,
                        terminal_cost=terminal_cost, terminal_constraints=terminal_constraints,
                        initial_guess=np.vstack([U, U[-1:]]).T,  # (nu, N+1): the input at t_N is free and unused
                        print_summary=False, minimize_method=o["method"],
                        minimize_options=options, minimize_kwargs=minimize_kwargs)
            except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
                return SolveResult.failure(self.name, ocp, guess, f"error: {exc}".splitlines()[0],
                                           time.perf_counter() - started)
            passes += 1
            iterations += int(getattr(res, "nit", 0) or 0)
            pr = res.problem
            counts += (pr.cost_evaluations, pr.constraint_evaluations + pr.eqconst_evaluations, pr.system_simulations)
            U = np.asarray(res.inputs, dtype=float).reshape(nu, N + 1)[:, :N].T.copy()
            reached = max(1.0, abs(objective(np.clip(U, f.lbu, f.ubu))))
            if not res.success or timed_out[0] or passes >= MAX_PASSES or reached > 0.1 * scale:
                break
            scale = reached
        elapsed = time.perf_counter() - started
        # SLSQP holds the input constraints to its tolerance (a violation of ~1e-8 relative): the plan is clipped
        # to the box, and Z rolled out from it.
        bound_violation = float(np.max(np.maximum(U - f.ubu, f.lbu - U), initial=0.0))
        U = np.clip(U, f.lbu, f.ubu)
        Z = ocp.rollout(x0, U)
        J = ocp.evaluate(Z, U, P)
        finite_ok = bool(np.all(np.isfinite(U)) and np.all(np.isfinite(J)))
        status = "timeout" if timed_out[0] else str(res.message)
        stats = {}
        if nq and o["method"] == "SLSQP" and getattr(res, "multipliers", None) is not None:
            stats["slsqp_nu"] = float(np.asarray(res.multipliers, dtype=float)[-nq])  # the first bound's
        stats.update({
            "cost_evaluations": float(counts[0]), "constraint_evaluations": float(counts[1]),
            "simulations": float(counts[2]), "bound_violation": bound_violation, "passes": float(passes),
        })
        return SolveResult(
            solver=self.name, status=status, success=bool(res.success) and finite_ok and not timed_out[0],
            Z=Z, U=U, J=J, objective=float(np.dot(scal.weights, J)),
            iterations=iterations, solve_time_s=elapsed,
            lam_dyn=np.zeros((N + 1, nx)), lam_u=np.zeros((N, nu)), lam_z=np.zeros((N + 1, nx)), nu=np.array([]),
            stats=stats,
        )


STATS = {
    "cost_evaluations": Stat("–", "python-control's cost function calls (finite differences included)"),
    "constraint_evaluations": Stat("–", "python-control's constraint function calls (inequality and equality)"),
    "simulations": Stat("–", "rollouts of the system (python-control's input_output_response)"),
    "passes": Stat("–", "SLSQP runs: one more from where a run ended when its objective fell below a tenth of the "
                        "start's (ftol rescaled)"),
    "bound_violation": Stat("–", "largest violation of the input box by SLSQP's answer, clipped before it is "
                                 "returned"),
    "slsqp_nu": Stat("–", "LO stage 2: SLSQP's QP multiplier of J_j ≤ δ_j at its last iterate (not reported as "
                          "ν: about 1e-3 relative of the exact one)"),
}

# g_N ≤ 0 is a terminal NonlinearConstraint.
CAPABILITIES = Capabilities(objective_bounds=True, state_bounds=True, multipliers=False, rti=False,
                            terminal_inequality=True)

register(Backend(
    name="control-optimal",
    method="python-control optimal.solve_ocp: single shooting, scipy SLSQP, finite-difference derivatives",
    options=ControlOptimalOptions,
    factory=ControlOptimalSolver,
    capabilities=CAPABILITIES,
    agreement_tol=1e-3,  # SLSQP on finite differences: gaps 1e-9 to 1e-6, outliers to 9e-4 (module docstring)
    requires=("control",),
    stats=STATS,
    default=False,
    not_default="seconds per solve (every derivative a finite difference through python-control's rollouts): "
                "a 30-step closed loop takes minutes; name it (--solvers control-optimal)",
    compare_steps=5,  # named in a comparison: 5 closed-loop steps (10 solves on LO) per run
))
