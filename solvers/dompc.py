"""do-mpc's ``MPC`` class on the same discrete-time problem, IPOPT underneath.

What the toolbox adds over the bare NLP (the ``ipopt`` backend) is measured here: the model
is a do-mpc ``Model('discrete')`` with the OCP's h as the right-hand side, the objective its
``lterm``/``mterm``, the stage data its time-varying parameters, the bounds its ``bounds`` and
``terminal_bounds``, and every solve goes through ``MPC.make_step``.

* **Time-varying parameters** (one set per stage k = 0 … N, do-mpc's ``_tvp``): the OCP's p_k,
  the stage weights W_i,k of every objective and the scalarisation weights c (the same at
  every stage). The terminal weights are constants of the OCP.
* **State z = (OCP state, q_j)**: for LO stage 2 (J_j ≤ δ_j, which couples all stages) each
  bounded objective gets an accumulated-cost state, q_j,0 = 0,
  q_j,k+1 = q_j,k + ℓ_j(z_k, u_k, p_k) + [k = N−1] V_j(h(z_k, u_k), p_N), so q_j,N = J_j exactly,
  and J_j ≤ δ_j is do-mpc's terminal bound q_j,N ≤ δ_j (set per solve in ``ub_opt_x``). Its
  bound multiplier is ν_j. The flag [k = N−1] and p_{k+1} are time-varying parameters too.
  WS and LO stage 1 use a model without q: the NLP is the ``ipopt`` backend's, reordered
  (do-mpc orders all states, then all inputs) and with z_0 = x̂ as an equality constraint
  where ``ipopt`` fixes z_0 by its bounds.
* **IPOPT options** are the ``ipopt`` backend's (``tol``, ``bound_relax_factor = 0``, the warm
  start settings), passed through ``settings.nlpsol_opts``; ``time_limit`` is IPOPT's
  ``max_wall_time``.
* **Warm start**: do-mpc warm-starts from the previous solution, unshifted, with its
  multipliers. The harness's guess (shifted plan, multipliers) is written into ``opt_x_num``,
  ``lam_x_num`` and ``lam_g_num`` instead, so both backends start from the same point.
* **Multipliers**: from ``lam_g_num``/``lam_x_num``, mapped to the harness's signs (do-mpc's
  dynamics rows are h(z_k, u_k) − z_{k+1}, the ``ipopt`` backend's z_{k+1} − h(z_k, u_k)).

do-mpc warns on import (optional features) and after ``setup`` without a Δu penalty; the
import is silenced, ``set_rterm`` is set to zero (the OCP has no Δu term), and any print of
do-mpc goes to stderr, so stdout carries only the CLI's JSON. do-mpc's data log (``mpc.data``)
is cleared at every solve, so a long closed loop does not grow it.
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
from solvers.compiled import per_ocp
from solvers.registry import Backend, Capabilities, Stat, register
from solvers.nlpsol.ipopt import IpoptOptions
from solvers.result import SolveResult

TIMEOUT_STATUSES = ("Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded")


@dataclass(frozen=True)
class DoMpcOptions(IpoptOptions):
    """The ipopt backend's options, given to the IPOPT inside do-mpc (the same solve, through the toolbox)."""


@contextlib.contextmanager
def _quiet():
    """do-mpc's warnings off, its prints to stderr (stdout carries the CLI's JSON)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with contextlib.redirect_stdout(sys.stderr):
            yield


def _do_mpc():
    with _quiet():
        import do_mpc
    return do_mpc


class _Built:
    """One do-mpc MPC for one OCP, set of bounded objectives and start, with its index maps.

    Holds no reference to the OCP (per_ocp's values must not).
    """

    def __init__(self, ocp: OCP, bounded: tuple[int, ...], warm: bool, ipopt_opts: dict) -> None:
        started = time.perf_counter()
        do_mpc = _do_mpc()
        N, nx, nu, n_p = ocp.N, ocp.nx, ocp.nu, ocp.np_stage
        nobj, nq = len(ocp.objectives), len(bounded)
        self.N, self.nx, self.nu, self.nq, self.bounded = N, nx, nu, nq, bounded
        with _quiet():
            model = do_mpc.model.Model("discrete", "SX")
            z = model.set_variable("_x", "z", shape=(nx, 1))
            q = [model.set_variable("_x", f"q{j}") for j in bounded]
            u = model.set_variable("_u", "u", shape=(nu, 1))
            p = model.set_variable("_tvp", "p", shape=(n_p, 1))
            w = [model.set_variable("_tvp", f"w{i}", shape=(ob.stage_weight.shape[1], 1))
                 for i, ob in enumerate(ocp.objectives)]
            c = model.set_variable("_tvp", "c", shape=(nobj, 1))
            if nq:
                last = model.set_variable("_tvp", "last")
                p_next = model.set_variable("_tvp", "p_next", shape=(n_p, 1))
            z_next = ocp.dynamics(z, u)
            model.set_rhs("z", z_next)

            def stage(i, zz, uu, pp, ww=None):
                r = ocp.objectives[i].stage_residual(zz, uu, pp)
                return ca.dot((w[i] if ww is None else ww) * r, r)

            def terminal(i, zz, pp):
                r = ocp.objectives[i].terminal_residual(zz, pp)
                return ca.dot(ca.DM(ocp.objectives[i].terminal_weight) * r, r)

            for qj, j in zip(q, bounded):
                model.set_rhs(f"q{j}", qj + stage(j, z, u, p) + last * terminal(j, z_next, p_next))
            model.setup()

            mpc = do_mpc.controller.MPC(model)
            mpc.settings.n_horizon = N
            mpc.settings.t_step = float(getattr(ocp, "dt", 1.0) or 1.0)  # unused by a discrete model but its clock
            mpc.settings.nlpsol_opts = dict(ipopt_opts)
            if warm:
                mpc.settings.nlpsol_opts.update(_WARM_OPTS)
            lterm = sum(c[i] * stage(i, z, u, p) for i in range(nobj))
            mterm = sum(c[i] * terminal(i, z, p) for i in range(nobj))
            mpc.set_objective(mterm=mterm, lterm=lterm)
            mpc.set_rterm(u=np.zeros(nu))  # the OCP has no Δu penalty (unset, do-mpc warns and sleeps)
            mpc.bounds["lower", "_u", "u"] = ocp.lbu
            mpc.bounds["upper", "_u", "u"] = ocp.ubu
            mpc.bounds["lower", "_x", "z"] = ocp.lbx
            mpc.bounds["upper", "_x", "z"] = ocp.ubx
            lbN, ubN = ocp.terminal_bounds
            mpc.terminal_bounds["lower", "z"] = lbN
            mpc.terminal_bounds["upper", "z"] = ubN
            tvp = mpc.get_tvp_template()
            mpc.set_tvp_fun(lambda t: tvp)
            mpc.prepare_nlp()  # mpc.setup() in two halves, to add the terminal inequality (do-mpc's documented way)
            g = getattr(ocp, "terminal_inequality", None)
            self.ng = 0 if g is None else g.size1_out(0)
            if g is not None:  # g_N(z_N, p_N) ≤ 0, a terminal set that is not a box
                mpc.nlp_cons.append(g(mpc.opt_x["_x", N, 0, -1][:nx], mpc.opt_p["_tvp", N, "p"]))
                mpc.nlp_cons_lb.append(np.full(self.ng, -np.inf))
                mpc.nlp_cons_ub.append(np.zeros(self.ng))
            mpc.create_nlp()
        self.mpc, self.tvp = mpc, tvp

        # Flat indices into do-mpc's structures (opt_x: all states, then all inputs; tvp per stage).
        ox = mpc.opt_x
        self.ix = np.array([ox.f["_x", k, 0, -1] for k in range(N + 1)], dtype=int)  # (N+1, nx+nq)
        self.iu = np.array([ox.f["_u", k, 0] for k in range(N)], dtype=int)  # (N, nu)
        self.n_opt_x = ox.shape[0]
        self.n_g = mpc.n_opt_lagr
        assert self.n_g == (N + 1) * (nx + nq) + self.ng, "unexpected do-mpc constraint layout"
        self.tp = np.array([tvp.f["_tvp", k, "p"] for k in range(N + 1)], dtype=int)
        self.tc = np.array([tvp.f["_tvp", k, "c"] for k in range(N + 1)], dtype=int)
        tv = np.zeros(tvp.shape[0])
        for i, ob in enumerate(ocp.objectives):
            iw = np.array([tvp.f["_tvp", k, f"w{i}"] for k in range(N)], dtype=int)
            tv[iw] = ob.stage_weight
        if nq:
            tv[tvp.f["_tvp", N - 1, "last"]] = 1.0
            self.tpn = np.array([tvp.f["_tvp", k, "p_next"] for k in range(N)], dtype=int)
        self.tv = tv
        # The guess of q: the objective accumulated along the guessed trajectory.
        Z = ca.SX.sym("Z", nx, N + 1)
        U = ca.SX.sym("U", nu, N)
        P = ca.SX.sym("P", n_p, N + 1)
        rows = []
        for j in bounded:
            acc, qs = 0, [ca.SX(0)]
            for k in range(N):
                acc = acc + stage(j, Z[:, k], U[:, k], P[:, k], ca.DM(ocp.objectives[j].stage_weight[k]))
                qs.append(acc)
            qs[-1] = qs[-1] + terminal(j, Z[:, N], P[:, N])
            rows.append(ca.horzcat(*qs))
        self.accumulated = ca.Function("accumulated", [Z, U, P], [ca.vertcat(*rows) if rows else ca.SX(0, N + 1)])
        # ∇_z V_j(z_N, p_N) (nx × nq): q_j,N carries V_j through h(z_N−1, u_N−1), so do-mpc's multiplier of
        # the last dynamics row, in the harness's sign, exceeds the ipopt backend's by Σ_j ν_j ∇V_j (mapped both
        # ways).
        zs, ps = ca.SX.sym("z", nx), ca.SX.sym("p", n_p)
        grads = [ca.gradient(terminal(j, zs, ps), zs) for j in bounded]
        self.terminal_gradients = ca.Function("dV", [zs, ps], [ca.horzcat(*grads) if grads else ca.SX(nx, 0)])
        self.build_s = time.perf_counter() - started

    def tvp_values(self, P: np.ndarray, weights: np.ndarray) -> np.ndarray:
        tv = self.tv.copy()
        tv[self.tp] = P
        tv[self.tc] = weights
        if self.nq:
            tv[self.tpn] = P[1:]
        return tv


_WARM_OPTS = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
    "ipopt.warm_start_slack_bound_push": 1e-6,
    "ipopt.mu_init": 1e-4,
}


class DoMpcSolver:
    """do-mpc's MPC.make_step on the OCP."""

    def __init__(self, name: str, options: DoMpcOptions) -> None:
        self.name = name
        self.options = options.as_dict()
        o = self.options
        self._ipopt = {
            "expand": True,
            "print_time": False,
            "record_time": True,  # CasADi's t_wall_total: the solver's own time (stat solver_s)
            "show_eval_warnings": False,
            "ipopt.sb": "yes",
            "ipopt.print_level": 0,
            "ipopt.tol": o["tol"],
            "ipopt.max_iter": o["max_iter"],
            "ipopt.acceptable_tol": o["acceptable_tol"],
            "ipopt.acceptable_iter": o["acceptable_iter"],
            "ipopt.mu_strategy": o["mu_strategy"],
            "ipopt.linear_solver": o["linear_solver"],
            "ipopt.nlp_scaling_method": o["nlp_scaling_method"],
            "ipopt.bound_relax_factor": 0.0,  # as the ipopt backend: the bounds as stated
            **({"ipopt.max_wall_time": float(o["time_limit"])} if o["time_limit"] > 0 else {}),
        }

    def _built(self, ocp: OCP, bounded: tuple[int, ...], warm: bool) -> tuple[_Built, bool]:
        key = ("do-mpc", tuple(sorted(self.options.items())), bounded, warm)
        fresh = []

        def build():
            fresh.append(True)
            return _Built(ocp, bounded, warm, self._ipopt)

        return per_ocp(ocp, key, build), bool(fresh)

    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        N, nx, nu = ocp.N, ocp.nx, ocp.nu
        warm = self.options["warm_start"] and guess.lam_dyn is not None
        bounded = tuple(j for j, _ in scal.bounds)
        try:
            b, fresh = self._built(ocp, bounded, warm)
        except RuntimeError as exc:  # IPOPT refused an option
            return SolveResult.failure(self.name, ocp, guess, f"error: {exc}".splitlines()[0])
        nq, mpc = b.nq, b.mpc
        start = time.perf_counter()
        # The guess, in do-mpc's variables.
        Z0 = np.array(guess.Z, dtype=float)
        Z0[0] = x0
        U0 = np.asarray(guess.U, dtype=float)
        X0 = np.hstack([Z0, np.asarray(b.accumulated(Z0.T, U0.T, P.T)).T]) if nq else Z0
        w0 = np.zeros(b.n_opt_x)
        w0[b.ix] = X0
        w0[b.iu] = U0
        mpc.opt_x_num.master = ca.DM(w0)
        b.tvp.master = ca.DM(b.tvp_values(P, np.asarray(scal.weights, dtype=float)))
        for j, delta in scal.bounds:  # J_j ≤ δ_j: the terminal bound on q_j,N
            mpc.ub_opt_x["_x", N, 0, -1, f"q{j}"] = float(delta)
        if warm:
            nu0 = guess.nu if guess.nu is not None and len(guess.nu) == nq else np.zeros(nq)
            lam_x = np.zeros(b.n_opt_x)
            lz = np.zeros((N + 1, nx)) if guess.lam_z is None else np.array(guess.lam_z, dtype=float)
            lz[0] = 0.0  # z_0 is free in do-mpc (fixed by a constraint)
            lam_x[b.ix[:, :nx]] = lz
            lam_x[b.iu] = 0.0 if guess.lam_u is None else guess.lam_u
            if nq:
                lam_x[b.ix[N, nx:]] = nu0
            lam_g = np.zeros((N + 1, nx + nq))
            lam_g[0, :nx] = guess.lam_dyn[0]
            lam_g[1:, :nx] = -np.asarray(guess.lam_dyn[1:])
            if nq:
                lam_g[N, :nx] -= np.asarray(b.terminal_gradients(Z0[N], P[N])) @ nu0
            lam_g[0, nx:] = -nu0
            lam_g[1:, nx:] = nu0
            mpc.lam_x_num = ca.DM(lam_x)
            mpc.lam_g_num = ca.DM(np.concatenate([lam_g.ravel(), np.zeros(b.ng)]))
        mpc.flags["initial_run"] = warm  # do-mpc passes lam_x_num/lam_g_num only after a first run
        mpc.flags["set_initial_guess"] = True  # opt_x_num holds the guess (else do-mpc warns and sleeps)
        mpc.reset_history()  # its data log: cleared, not grown over a closed loop
        xq0 = np.concatenate([np.asarray(x0, dtype=float), np.zeros(nq)])
        try:
            with _quiet():
                mpc.make_step(xq0)
        except RuntimeError as exc:  # a failure inside an evaluation
            return SolveResult.failure(self.name, ocp, guess, f"error: {exc}".splitlines()[0],
                                       time.perf_counter() - start)
        w = np.asarray(mpc.opt_x_num.master).ravel()
        lx = np.asarray(mpc.lam_x_num).ravel()
        lg = np.asarray(mpc.lam_g_num).ravel()[: (N + 1) * (nx + nq)].reshape(N + 1, nx + nq)
        elapsed = time.perf_counter() - start
        stats = mpc.solver_stats
        X = w[b.ix]
        Z, U = X[:, :nx].copy(), w[b.iu].copy()
        Z[0] = x0  # do-mpc's z_0 = x̂ is an equality constraint: it holds to rounding (1e-36), made exact
        lam_dyn = np.vstack([lg[:1, :nx], -lg[1:, :nx]])
        lam_z = lx[b.ix[:, :nx]].copy()
        lam_z[0] = 0.0
        lam_u = lx[b.iu].copy()
        nu_ = lx[b.ix[N, nx:]].copy() if nq else np.array([])
        if nq:
            lam_dyn[N] -= np.asarray(b.terminal_gradients(Z[N], P[N])) @ nu_
        status = stats.get("return_status", "unknown")
        finite = bool(np.all(np.isfinite(w)))
        out = {"solver_s": float(stats.get("t_wall_total", np.nan))}
        if fresh:
            out["build_s"] = b.build_s
        J = ocp.evaluate(Z, U, P)
        return SolveResult(
            solver=self.name,
            status="timeout" if status in TIMEOUT_STATUSES else status,
            success=bool(stats.get("success", False)) and finite,
            Z=Z, U=U, J=J, objective=float(np.dot(scal.weights, J)),
            iterations=int(stats.get("iter_count", 0)), solve_time_s=elapsed,
            lam_dyn=lam_dyn, lam_u=lam_u, lam_z=lam_z, nu=nu_, stats=out,
        )


STATS = {
    "solver_s": Stat("s", "IPOPT's own wall time inside do-mpc's make_step (CasADi's t_wall_total); "
                          "solve_time_s − solver_s is do-mpc's overhead"),
    "build_s": Stat("s", "time building the do-mpc model, MPC and its nlpsol (first solve of a problem only)"),
}

# g_N ≤ 0 is imposed (its multipliers are not reported).
CAPABILITIES = Capabilities(objective_bounds=True, state_bounds=True, multipliers=True, rti=False,
                            terminal_inequality=True)

register(Backend(
    name="do-mpc",
    method="do-mpc MPC (discrete model, tvp per stage) on IPOPT (CasADi nlpsol), multiple shooting, exact Hessian",
    options=DoMpcOptions,
    factory=DoMpcSolver,
    capabilities=CAPABILITIES,
    agreement_tol=1e-6,
    requires=("do_mpc",),
    stats=STATS,
))
