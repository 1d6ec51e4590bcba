"""The acados solver: a generated SQP or SQP-RTI solver per problem structure, one C call per solve.

For each OCP, set of bounded objectives and compiled options, the solver library comes
from the on-disk cache (solvers/acados/build.py; built on a miss) and is loaded once per
process (:class:`_Native`, kept by ``per_ocp``). Its buffers are bound to the C shim once
(solvers/acados/shim.py); a solve copies x̂, the stage parameters, the guess with its multipliers
and δ into them and makes one call, in which the shim writes the start in acados' units, solves,
and maps the solution back (J_i included) for the solve to copy out.

Fallback (``acados-sqp``, option ``fallback``): where the exact-Hessian solve ends with a QP
that HPIPM could not solve (qp_failure, nan_detected, min_step), the same start goes to a second
generated solver with the Gauss-Newton Hessian. Measured cause, cold WS starts of paper-ws and
authors-ws at N = 40 and 80: after two or three SQP iterations CONVEXIFY's regularised QP
still has an indefinite reduced Hessian, and HPIPM's factorisation returns NaN (status 3) under
partial and full condensing, in every HPIPM mode, with Levenberg-Marquardt terms, and qpOASES
reports a failed initialisation; PROJECT_REDUC_HESS solves N = 40 but not paper-ws at N = 80.
Gauss-Newton's QPs are convex and solve; the iteration converges linearly, to the same KKT
point (acados' stationarity residual is that of the exact Lagrangian). Not with a bounded
objective (LO stage 2): there J_j lives only in the accumulator's dynamics, whose curvature
ν ∇²J_j Gauss-Newton drops (it ran into max_iter on each LO stage-2 QP failure of the paper-lo
closed loop); those go to the exact Hessian under PROJECT_REDUC_HESS, which solves them.

Two more retries, each on the same problem and shown in ``acados_fallback``: a solve that creeps
to max_iter on short merit-backtracking steps continues from its last iterate with full steps
(option ``full_step_iter``, :meth:`AcadosSolver._full_step`), and a warm LO stage 2 that fails from
the previous step's ν is solved once more from ν = 0 (option ``nu_retry``, :meth:`AcadosSolver._attempt`).

Scaling (exact changes of variables, undone on the way out): the model's input is u / D
(D: the largest bound of each input, solvers/acados/build.py), and acados minimises σ f
with σ = ``objective_scale`` (by default AUTO_SCALE / the largest weight): acados'
CONVEXIFY adds δ = 1e-4 and projects onto eigenvalues ≥ 1e-4 in absolute terms, and with
weights from 1e-3 to 1e5 its convexified stage blocks are so ill-conditioned that HPIPM
returns NaN away from the solution. Its multipliers are σ times ours.

Multipliers, in the SolveResult conventions (those of the IPOPT backend: L = f + λᵀ g with
g = z_{k+1} − F(z_k, u_k), bound multipliers > 0 at the upper bound): acados' π_k belongs
to L = σ f + π_kᵀ (F − x_{k+1}), so ``lam_dyn[k+1] = −π_k / σ``; its ``lam`` holds
[lbu, lbx, ubu, ubx] per stage, all ≥ 0, so ``lam_u = (λ_ubu − λ_lbu) / (σ D)``, ``lam_z``
likewise on the bounded components, ``lam_dyn[0] = (λ_ubx0 − λ_lbx0) / σ`` on stage 0 (the
initial condition is a bound there), and ν_j = λ_ubx,N − λ_lbx,N of the accumulator
a_j,N = σ J_j ≤ σ δ_j (σ ν_j in acados' σ f, over σ: ν_j itself).
"""

from __future__ import annotations

import ctypes
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import casadi as ca
import numpy as np

from problems.ocp import OCP, Guess, Scalarization
from solvers.acados import build, install
from solvers.acados.shim import STAT_FIELDS
from solvers.compiled import per_ocp
from solvers.result import SolveResult

STATUS = {-1: "acceptable", 0: "success", 1: "nan_detected", 2: "max_iter", 3: "min_step", 4: "qp_failure", 5: "ready",
          100: "timeout"}
AUTO_SCALE = 10.0  # objective_scale = 0: σ = AUTO_SCALE / the largest weight (cold starts of the built-in
# scenarios: 10 converges on all, 100 fails LO stage 1 of paper-lo, 3 fails LO stage 2 of paper-lo)
_S = {name: i for i, name in enumerate(STAT_FIELDS)}
# Options compiled into the generated solver (a change means another build); the rest are read per solve.
COMPILED = ("hessian", "regularize", "globalization", "qp_solver", "cond_N", "hpipm_mode", "qp_ric_alg",
            "qp_max_iter", "qp_warm_start", "qp_tol", "levenberg_marquardt", "step_length",
            "alpha_min", "alpha_reduction", "cost", "scale_inputs")
INF = 1e10
RETRY = (1, 3, 4)  # nan_detected, min_step, qp_failure: the exact Hessian's QPs broke down, Gauss-Newton's may not
CREPT = 5  # a solve at max_iter whose last steps were all short continues with full ones (see _full_step); paper-lo's
# crept for 85 steps at alpha_min, and a short step or two (the first QPs of a warm LO stage 2) are common


def resolve_qp_solver(ocp: OCP, compiled: dict) -> dict:
    """``compiled`` with qp_solver AUTO resolved for this OCP (see AcadosOptions.qp_solver).

    Equality bounds on z_N (ξ̃_N = 0, the terminal set of Section V) make the terminal cost-to-go
    of HPIPM's Riccati recursion unbounded as its interior point converges: it returns NaN within
    the first QP even with a Gauss-Newton Hessian, while the condensed dense QP solves.
    """
    if compiled["qp_solver"] != "AUTO":
        return compiled
    lbN, ubN = ocp.terminal_bounds
    equal = bool(np.any((lbN == ubN) & np.isfinite(lbN)))
    return {**compiled, "qp_solver": "FULL_CONDENSING_HPIPM" if equal else "PARTIAL_CONDENSING_HPIPM"}


@dataclass
class _Failed:
    """A structure whose solver could not be built or loaded: every solve returns this status."""

    status: str


def _terms_functions(ocp: OCP) -> tuple[ca.Function, ca.Function]:
    """Of (Z, U, P): J_i (no,) and the cumulative stage terms of each J_i (no, N+1); J_i alone.

    Inputs are the row-per-stage arrays as they are (their C order is CasADi's column-major
    layout of the columns-per-stage matrices).
    """
    N, nx, nu, npar = ocp.N, ocp.nx, ocp.nu, ocp.np_stage
    Z, U, P = ca.SX.sym("Z", nx, N + 1), ca.SX.sym("U", nu, N), ca.SX.sym("P", npar, N + 1)
    rows = []
    for o in ocp.objectives:
        acc, row = 0, [ca.SX(0)]
        for k in range(N):
            r = o.stage_residual(Z[:, k], U[:, k], P[:, k])
            acc = acc + ca.dot(o.stage_weight[k] * r, r)
            row.append(acc)
        rows.append(ca.horzcat(*row))
    J = ca.vertcat(*ocp.objective_expressions(Z, U, P))
    return (ca.Function("acados_terms", [Z, U, P], [J, ca.densify(ca.vertcat(*rows))]),
            ca.Function("acados_objectives", [Z, U, P], [J]))


class _Terms:
    """The OCP's terms functions compiled (solvers/acados/build.py, terms_library), for the shim to call: through
    CasADi's own buffers the evaluation of J cost 6 µs a solve, more than the rest of the harness should."""

    def __init__(self, ocp: OCP) -> None:
        functions = _terms_functions(ocp)
        self.library = ctypes.CDLL(str(build.terms_library(functions)), mode=ctypes.RTLD_LOCAL)
        address = lambda name: ctypes.cast(getattr(self.library, name), ctypes.c_void_p).value  # noqa: E731
        self.terms, self.objectives = (address(f.name()) for f in functions)
        self.works = np.array([address(f"{f.name()}_work") for f in functions], dtype=np.uintp)


def _views(block: np.ndarray, *shapes: tuple[int, ...]) -> list[np.ndarray]:
    """Consecutive views of ``block`` in these shapes."""
    views, at = [], 0
    for shape in shapes:
        size = math.prod(shape)
        views.append(block[at : at + size].reshape(shape))
        at += size
    return views


class _Native:
    """One generated solver loaded in this process, with its bound buffers and index maps."""

    def __init__(self, library: Path, spec: dict, ocp: OCP, mode: str, terms: _Terms, verbose: bool = False) -> None:
        self.library = ctypes.CDLL(str(library), mode=ctypes.RTLD_LOCAL)
        self.terms = terms  # its library stays loaded while the shim may call it
        N, nx, nu, npar = ocp.N, ocp.nx, ocp.nu, ocp.np_stage
        self.bounded = tuple(spec["bounded"])
        nb = len(self.bounded)
        self.N, self.nx, self.nu, self.nxa, self.nb = N, nx, nu, nx + nb, nb
        dims = np.zeros(6 + N + 2, dtype=np.int32)
        dims[5] = mode == "rti"
        dims[-1] = verbose
        lib = self.library
        lib.mompc_create.restype = ctypes.c_void_p
        lib.mompc_create.argtypes = [ctypes.c_void_p]
        lib.mompc_free.argtypes = [ctypes.c_void_p]
        lib.mompc_bind.restype = ctypes.c_void_p
        lib.mompc_bind.argtypes = [ctypes.c_void_p] * 9 + [ctypes.c_int] + [ctypes.c_void_p] * 14
        lib.mompc_unbind.argtypes = [ctypes.c_void_p]
        lib.mompc_run.restype = ctypes.c_int
        lib.mompc_run.argtypes = [ctypes.c_void_p]
        lib.mompc_full_step.argtypes = [ctypes.c_void_p, ctypes.c_int]
        lib.mompc_short_steps.restype = ctypes.c_int
        lib.mompc_short_steps.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int)]
        self._free, self._unbind = lib.mompc_free, lib.mompc_unbind
        self.handle = lib.mompc_create(dims.ctypes.data)
        self.buffers = None
        if not self.handle:
            raise RuntimeError("acados could not create the solver")
        nlam = dims[6:-1].astype(int)
        no = len(ocp.objectives)
        nr = [o.stage_weight.shape[1] for o in ocp.objectives]
        nrN = [len(o.terminal_weight) for o in ocp.objectives]
        self.npa = int(dims[3])
        if self.npa != npar + no + sum(nr) + sum(nrN) + (nb + 1 + npar if nb else 0) or int(dims[1]) != self.nxa:
            raise RuntimeError("the generated solver's dimensions differ from the problem's")
        self.np_stage, self.no = npar, no
        self.D = np.asarray(spec["u_scale"], dtype=float)  # the model's input is u / D
        weights = [w for o in ocp.objectives for w in (np.ravel(o.stage_weight), np.ravel(o.terminal_weight))]
        self.auto_scale = AUTO_SCALE / max(1.0, max(float(np.max(np.abs(w))) for w in weights if w.size))
        # Buffers: rows per stage, C order (what the shim reads and writes).
        self.x0 = np.zeros(self.nxa)
        self.par = np.zeros((N + 1, self.npa))
        self.x = np.zeros((N + 1, self.nxa))
        self.u = np.zeros((N, nu))
        self.pi = np.zeros((N, self.nxa))
        self.lam = np.zeros(int(nlam.sum()))
        self.stats = np.zeros(len(STAT_FIELDS))
        col = npar + no  # the weights are parameters: written once
        for i, o in enumerate(ocp.objectives):
            self.par[:N, col : col + nr[i]] = o.stage_weight
            col += nr[i]
        for i, o in enumerate(ocp.objectives):
            self.par[:, col : col + nrN[i]] = o.terminal_weight
            col += nrN[i]
        self.col_c, self.col_g = npar, 0
        if nb:  # bounded: (g, e, p_next) close the parameter vector
            self.col_g = col
            self.par[N - 1, col + nb] = 1.0  # e_k: the terminal term joins the accumulator on stage N−1
        lbN, ubN = ocp.terminal_bounds
        idx_x = np.nonzero(np.isfinite(ocp.lbx) | np.isfinite(ocp.ubx))[0]
        idx_N = np.nonzero(np.isfinite(lbN) | np.isfinite(ubN))[0]
        # Stage N's bounds: z_N's finite ones, then the accumulators' (set per solve).
        self.lbN = np.concatenate([np.where(np.isfinite(lbN[idx_N]), lbN[idx_N], -INF), np.zeros(nb)])
        self.ubN = np.concatenate([np.where(np.isfinite(ubN[idx_N]), ubN[idx_N], INF), np.zeros(nb)])
        # The signed multipliers m = (lam_u (N·nu), lam_dyn[0] (nx), lam_z on the bounded entries, ν) sit in
        # lam at `up` (m > 0) and `lo` (m < 0): stage k holds [lbu, lbx, ubu, ubx] (lbx: its bounded states).
        offsets = np.concatenate([[0], np.cumsum(nlam)])
        up, lo, self.z_rows, self.z_cols = [], [], [], []
        for k in range(N):
            o, nbx = offsets[k], (self.nxa if k == 0 else len(idx_x))
            half = nu + nbx
            if 2 * half != nlam[k]:
                raise RuntimeError(f"unexpected multiplier layout on stage {k}")
            up += list(o + half + np.arange(nu))
            lo += list(o + np.arange(nu))
        o = offsets[0]
        up += list(o + 2 * nu + self.nxa + np.arange(nx))  # stage 0: [lbu, lbx0 (nxa), ubu, ubx0]
        lo += list(o + nu + np.arange(nx))
        for k in range(1, N):
            for j, i in enumerate(idx_x):
                half = nu + len(idx_x)
                self.z_rows.append(k)
                self.z_cols.append(i)
                up.append(offsets[k] + half + nu + j)
                lo.append(offsets[k] + nu + j)
        half = len(idx_N) + nb
        if 2 * half != nlam[N]:
            raise RuntimeError("unexpected multiplier layout on stage N")
        for j, i in enumerate(idx_N):
            self.z_rows.append(N)
            self.z_cols.append(i)
            up.append(offsets[N] + half + j)
            lo.append(offsets[N] + j)
        up += list(offsets[N] + half + len(idx_N) + np.arange(nb))
        lo += list(offsets[N] + len(idx_N) + np.arange(nb))
        self.up, self.lo = np.array(up, dtype=np.intp), np.array(lo, dtype=np.intp)
        # Stage 0's lower bounds on a_0 (= 0): their multiplier is π_0 of the accumulators (∂L/∂a_0 = π_0 − λ).
        self.a0_lo = offsets[0] + nu + nx + np.arange(nb)
        self.z_rows, self.z_cols = np.array(self.z_rows, dtype=np.intp), np.array(self.z_cols, dtype=np.intp)
        self.nz = len(self.z_rows)
        # The slacks t of a start (same layout as lam), t = sign·v + off, v = x[src] or u[−1−src]: consistent
        # with the start, as acados' residuals and merit function expect (with t = 0 a warm start crawls).
        src, sign, off = [], [], []
        lbu, ubu = ocp.lbu / self.D, ocp.ubu / self.D
        lbx = np.where(np.isfinite(ocp.lbx), ocp.lbx, -INF)
        ubx = np.where(np.isfinite(ocp.ubx), ocp.ubx, INF)
        for k in range(N):
            u_src = [-1 - (k * nu + i) for i in range(nu)]
            x_idx = np.arange(self.nxa) if k == 0 else idx_x
            x_src = [k * self.nxa + int(i) for i in x_idx]
            x_sign = [0.0] * len(x_idx) if k == 0 else [1.0] * len(x_idx)  # stage 0: x = x̂, t = 0
            x_lo = [0.0] * len(x_idx) if k == 0 else list(-lbx[idx_x])
            x_up = [0.0] * len(x_idx) if k == 0 else list(ubx[idx_x])
            src += u_src + x_src + u_src + x_src
            sign += [1.0] * nu + x_sign + [-1.0] * nu + [-s for s in x_sign]
            off += list(-lbu) + x_lo + list(ubu) + x_up
        x_src = [N * self.nxa + int(i) for i in idx_N] + [N * self.nxa + nx + j for j in range(nb)]
        src += x_src + x_src
        sign += [1.0] * len(x_src) + [-1.0] * len(x_src)
        off += list(-self.lbN) + list(self.ubN)
        self.t_src = np.array(src, dtype=np.int32)
        self.t_sign, self.t_off = np.array(sign), np.array(off)
        self.t = np.zeros(len(src))
        if len(src) != len(self.lam):
            raise RuntimeError("unexpected slack layout")
        n_lo = offsets[N] + len(idx_N)  # the accumulators' entries of t: lower, then upper bounds
        self.t_acc_lo = n_lo + np.arange(nb)
        self.t_acc_up = offsets[N] + half + len(idx_N) + np.arange(nb)
        self.m_scale = np.concatenate([np.tile(self.D, N), np.ones(nx + self.nz + nb)])  # acados' m / σ: ours × this
        # What a solve copies in (the shim writes the start from it) and what it copies out (the SolveResult's
        # arrays, mapped back by the shim): one block each, a view per array.
        self.x0_z = self.x0[:nx]
        self.inputs = np.zeros((N + 1) * npar + no + 3 * (N + 1) * nx + 2 * N * nu + 2 * nb)
        (self.in_P, self.in_w, self.in_Z, self.in_U, self.in_lam_dyn, self.in_lam_u, self.in_lam_z, self.in_nu,
         self.in_delta) = _views(self.inputs, (N + 1, npar), (no,), (N + 1, nx), (N, nu), (N + 1, nx), (N, nu),
                                 (N + 1, nx), (nb,), (nb,))
        self.out = np.zeros(3 * (N + 1) * nx + 2 * N * nu + no + nb)
        self.o_Z, self.o_U, self.o_J, self.o_lam_dyn, self.o_lam_u, self.o_lam_z, self.o_nu = _views(
            self.out, (N + 1, nx), (N, nu), (no,), (N + 1, nx), (N, nu), (N + 1, nx), (nb,))
        self.args = np.zeros(5)  # mompc_run's: time_limit, max_iter, tol, σ, start
        self.layout = np.concatenate([[npar, no, nb, len(self.up), self.nz, self.col_c, self.col_g], self.up, self.lo,
                                      self.z_rows * nx + self.z_cols, self.a0_lo, self.t_acc_lo, self.t_acc_up,
                                      self.bounded]).astype(np.int32)
        self.buffers = lib.mompc_bind(self.handle, self.x0.ctypes.data, self.par.ctypes.data, self.x.ctypes.data,
                                      self.u.ctypes.data, self.pi.ctypes.data, self.lam.ctypes.data,
                                      self.lbN.ctypes.data, self.ubN.ctypes.data, len(self.ubN) if nb else 0,
                                      self.stats.ctypes.data, self.t_src.ctypes.data, self.t_sign.ctypes.data,
                                      self.t_off.ctypes.data, self.t.ctypes.data, self.layout.ctypes.data,
                                      self.m_scale.ctypes.data, self.D.ctypes.data, self.inputs.ctypes.data,
                                      self.out.ctypes.data, self.args.ctypes.data, terms.terms, terms.objectives,
                                      terms.works.ctypes.data)
        if not self.buffers:
            raise RuntimeError("acados: the shim could not allocate its buffers")
        self.run = lib.mompc_run
        self.full_step, self.short_steps = lib.mompc_full_step, lib.mompc_short_steps

    def __del__(self) -> None:
        buffers, self.buffers = getattr(self, "buffers", None), None
        if buffers:
            self._unbind(buffers)
        handle, self.handle = getattr(self, "handle", None), None
        if handle:
            self._free(handle)


class _Entry:
    """What a solver keeps per (OCP, bounded objectives): the native solver."""

    def __init__(self) -> None:
        self.native: _Native | _Failed | None = None
        self.reported = False


def _warm_nu(guess: Guess, nb: int) -> bool:
    """Whether a warm start carries a multiplier ν > 0 of a bounded objective."""
    nu = guess.nu
    return guess.lam_dyn is not None and nu is not None and len(nu) == nb and bool(np.any(np.asarray(nu) > 0))


@dataclass(slots=True)
class _Attempt:
    """One attempt of a solve (AcadosSolver._attempt): the solver whose buffers hold the iterate to report,
    its σ and status, the statistics of the runs before it (None: none), what ran (the acados_fallback
    statistic's terms) and the seconds spent building a fallback solver."""

    entry: _Entry
    n: _Native
    sigma: float
    code: int
    spent: np.ndarray | None = None
    how: int = 0
    build_s: float = 0.0


class AcadosSolver:
    """acados' SQP (``mode = "sqp"``) or SQP-RTI (``"rti"``) on the OCP as given."""

    def __init__(self, name: str, options, mode: str) -> None:
        self.name = name
        self.mode = mode
        self.options = options.as_dict()
        self.time_limit = float(self.options.get("time_limit", 0.0))
        self.objective_scale = float(self.options["objective_scale"])
        self.acceptable_tol = float(self.options["acceptable_tol"])
        self.max_iter = int(self.options["max_iter"]) if mode == "sqp" else 1
        self.tol = float(self.options["tol"])
        # The full-step continuation after max_iter (option full_step_iter): merit backtracking only.
        merit = mode == "sqp" and self.options["globalization"] == "MERIT_BACKTRACKING"
        self.full_step_iter = int(self.options["full_step_iter"]) if merit else 0
        self.nu_retry = mode == "sqp" and bool(self.options["nu_retry"])
        self._compiled = {k: self.options[k] for k in COMPILED}
        self._compiled["mode"] = mode
        self._key = ("acados", mode, tuple(sorted(self._compiled.items())))
        # The fallback solvers (option fallback): without and with a bounded objective; None where there is none.
        self._fallbacks: list[tuple[tuple, dict] | None] = [None, None]
        if mode == "sqp" and self.options["fallback"] == "AUTO" and self.options["hessian"] == "EXACT":
            if self.options["cost"] == "NONLINEAR_LS":
                self._fallbacks[0] = self._variant(hessian="GAUSS_NEWTON", regularize="NO_REGULARIZE")
            if self.options["regularize"] != "PROJECT_REDUC_HESS":
                self._fallbacks[1] = self._variant(regularize="PROJECT_REDUC_HESS")

    def _variant(self, **changes: str) -> tuple[tuple, dict]:
        compiled = {**self._compiled, **changes}
        return ("acados", self.mode, tuple(sorted(compiled.items()))), compiled

    # -- construction ---------------------------------------------------------------
    def _entry(self, ocp: OCP, bounded: tuple[int, ...], key: tuple, compiled: dict) -> tuple[_Entry, float | None]:
        entry = per_ocp(ocp, (key, bounded), _Entry)
        if entry.native is not None:
            return entry, None
        started = time.perf_counter()
        entry.native = self._load(ocp, bounded, compiled)
        return entry, time.perf_counter() - started  # build_s: reported by the first solve only

    def _load(self, ocp: OCP, bounded: tuple[int, ...], compiled: dict) -> _Native | _Failed:
        try:
            install.load()
            library, spec, _ = build.solver_library(ocp, bounded, resolve_qp_solver(ocp, compiled))
            terms = per_ocp(ocp, "acados-terms", lambda: _Terms(ocp))
            return _Native(library, spec, ocp, self.mode, terms, bool(self.options["verbose"]))
        except install.AcadosUnavailable as exc:
            return _Failed(f"unavailable: {exc}")
        except (build.BuildError, OSError, RuntimeError) as exc:
            return _Failed(f"error: {exc}".splitlines()[0])

    # -- solve ----------------------------------------------------------------------
    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult:
        bounded = tuple(j for j, _ in scal.bounds)
        entry, build_s = self._entry(ocp, bounded, self._key, self._compiled)
        started = time.perf_counter()
        if isinstance(entry.native, _Failed):
            return SolveResult.failure(self.name, ocp, guess, entry.native.status)
        run = self._attempt(ocp, entry, x0, P, scal, guess, bounded, started)
        if run.code > 0 and run.code != 100 and self.nu_retry and _warm_nu(guess, len(bounded)):
            if self._left(started + run.build_s) is not None:  # once more from ν = 0 (see _attempt)
                before = run.n.stats + (0.0 if run.spent is None else run.spent)
                again = self._attempt(ocp, entry, x0, P, scal, replace(guess, nu=None), bounded,
                                      started + run.build_s)
                again.spent = before if again.spent is None else again.spent + before
                again.how |= run.how | 4
                again.build_s += run.build_s
                run = again
        if run.build_s:  # like the first build, not part of the solve's time
            build_s = (build_s or 0.0) + run.build_s
        return self._result(run.n, scal, run.code, run.spent, started + run.build_s, build_s, float(run.how))

    def _attempt(self, ocp: OCP, entry: _Entry, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess,
                 bounded: tuple[int, ...], started: float) -> _Attempt:
        """One solve from ``guess``: the first solver, its fallback after a QP failure (option fallback), the
        full-step continuation after max_iter (option full_step_iter), each in the time limit left.

        The retry from ν = 0 (option nu_retry, :meth:`solve`), measured on LO stage 2 of authors-lo (3 of
        200 steps failed) and line-lo (5 of 200): started at the stage-1 minimiser with the previous step's
        ν (within 20 % of IPOPT's), the first QP leaves J1 ≤ δ inactive (ν_QP ~ 1e-8: ∇J1 ≈ 0 there, the
        linearised row is degenerate), so its full step drops ν∇²J1 from the next Hessian and moves J1 past
        δ; that QP's step ends at alpha_min and the one after fails in HPIPM (NaN), under CONVEXIFY and
        under PROJECT_REDUC_HESS alike. From ν = 0 the same start converges (30 to 60 iterations) to
        IPOPT's ν and J2, as casadi-sqp's retry does (solvers/nlpsol/sqpmethod.py).
        """
        n = entry.native
        sigma = self.objective_scale or n.auto_scale  # acados minimises σ f
        left = self._left(started)
        code = self._run(n, x0, P, scal, guess, sigma, len(bounded), 1e-9 if left is None else left)
        run = _Attempt(entry, n, sigma, code)
        fallback = self._fallbacks[bool(bounded)]
        if code in RETRY and fallback is not None:
            left = self._left(started)
            if left is not None:
                second, second_build = self._entry(ocp, bounded, *fallback)
                if not isinstance(second.native, _Failed):
                    m = second.native
                    run = _Attempt(second, m, self.objective_scale or m.auto_scale, code, n.stats.copy(), 1)
                    run.code = self._run(m, x0, P, scal, guess, run.sigma, len(bounded), left)
                    run.build_s = second_build or 0.0
        if run.code in (2, -1) and self.full_step_iter and self._crept(run.n):
            left = self._left(started + run.build_s)
            if left is not None:
                run.code, run.spent, used = self._full_step(run.n, run.sigma, run.code, run.spent, left)
                run.how |= 2 * used
        return run

    def _left(self, started: float) -> float | None:
        """The time limit left for another run (0: none), None where it is spent."""
        if self.time_limit <= 0:
            return 0.0
        left = self.time_limit - (time.perf_counter() - started)
        return left if left > 0 else None

    def _crept(self, n: _Native) -> bool:
        """Whether n's last run (at max_iter, acceptable or not) ended on short steps only: the last CREPT
        steps of its last call into acados, or all of them where it made fewer, below a full step."""
        steps = ctypes.c_int(0)
        short = n.short_steps(n.handle, ctypes.byref(steps))
        return short > 0 and short >= min(CREPT, steps.value)

    def _full_step(self, n: _Native, sigma: float, code: int, spent: np.ndarray | None,
                   time_limit: float) -> tuple[int, np.ndarray, bool]:
        """Continue a solve that ended at max_iter from its last iterate, with full steps (FIXED_STEP),
        for at most full_step_iter iterations: (status, the statistics of the runs before the reported
        one, whether the continuation's iterate is reported).

        Measured cause, paper-lo's closed loop (19 of 200 steps failed at max_iter in LO stage 2): there
        J1 ≤ δ is active with ν from 5e4 to 1.6e5 (ν grows as δ = 1.01 J1* shrinks), and once the iterate
        is within res_stat ~ 1e-2 of the KKT point (acados' units; dynamics residual 1e-11) the ℓ1 merit
        function no longer decreases along the QP step (the multiplier-weighted second-order residuals
        outweigh the cost's change, the Maratos effect): merit backtracking rejects every trial step down to
        alpha_min and the iteration moves by 0.058 of a step per iteration, res_stat shrinking by 6 %,
        until max_iter. From that iterate one full step converges (all 23 such steps of the 200). acados'
        second-order correction (globalization_use_SOC) fails in HPIPM on these QPs instead. The buffers
        hold the last iterate (x, u, π, λ; the slacks follow from x and u), so the run continues exactly
        where the first stopped; where the continuation does not converge, that iterate and its status
        are reported (its mapped result restored with it), with the continuation's iterations and times added.
        """
        buffers = (n.x, n.u, n.pi, n.lam, n.out, n.stats)
        before = [a.copy() for a in buffers]
        n.full_step(n.handle, 1)
        try:
            n.args[:] = (time_limit, self.full_step_iter, self.tol, sigma, 0)  # from the iterate the buffers hold
            raw = n.run(n.buffers)
        finally:
            n.full_step(n.handle, 0)
        s = n.stats
        if raw == 2 and max(s[7], s[8], s[9], s[10]) <= self.acceptable_tol:
            raw = -1
        if raw == 0 or (raw == -1 and code == 2):
            return raw, before[-1] if spent is None else before[-1] + spent, True
        extra = s.copy() if spent is None else s + spent
        for buffer, value in zip(buffers, before):
            buffer[:] = value
        return code, extra, False

    def _run(self, n: _Native, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess, sigma: float,
             nb: int, time_limit: float) -> int:
        """Copy the start into n's inputs and make the one call (the shim writes it into acados in its units,
        solves and maps the result back): acados' status (−1: acceptable). ``a[...] = b``: half the time of
        ``a[:] = b``."""
        n.x0_z[...] = x0
        n.in_P[...] = P
        n.in_w[...] = scal.weights
        n.in_Z[...] = guess.Z
        n.in_U[...] = guess.U
        start = 1
        if guess.lam_dyn is not None:  # warm: the multipliers too
            start = 3
            n.in_lam_dyn[...] = guess.lam_dyn
            n.in_lam_u[...] = guess.lam_u
            if n.nz:
                n.in_lam_z[...] = guess.lam_z
            if nb:
                nu0 = guess.nu
                n.in_nu[...] = nu0 if nu0 is not None and len(nu0) == nb else 0.0
        if nb:
            n.in_delta[...] = [d for _, d in scal.bounds]
        args = n.args
        args[0], args[1], args[2], args[3], args[4] = time_limit, self.max_iter, self.tol, sigma, start
        code = n.run(n.buffers)
        if code == 2 and self.mode == "sqp":
            s = n.stats
            if max(s[7], s[8], s[9], s[10]) <= self.acceptable_tol:
                code = -1  # the iteration limit, at residuals within acceptable_tol: a success
        return code

    def _result(self, n: _Native, scal: Scalarization, code: int, spent: np.ndarray | None, started: float,
                build_s: float | None, how: float = 0.0) -> SolveResult:
        """The solution the shim mapped back into n's outputs, copied (the next solve overwrites them); ``spent``:
        the statistics of the runs whose result is not the one reported (a failed exact-Hessian solve before a
        fallback, a continuation; their iterations, times and calls are added), None without any; ``how``: the
        acados_fallback statistic."""
        lam_dyn, lam_u, lam_z, nu = n.o_lam_dyn.copy(), n.o_lam_u.copy(), n.o_lam_z.copy(), n.o_nu.copy()
        if code <= 0 and not n.stats[13]:  # J not finite (STAT_FIELDS' "finite")
            code = 1
        elapsed = time.perf_counter() - started
        # Where the solve's time has always ended: Z, U, J copied, the statistics and the SolveResult made after.
        Z, U, J = n.o_Z.copy(), n.o_U.copy(), n.o_J.copy()
        own = n.stats.tolist()
        s = own if spent is None else (n.stats + spent).tolist()
        solver_s = s[2]
        stats = {
            "solver_s": solver_s, "lin_s": s[3], "qp_s": s[4], "qp_solver_s": s[5], "reg_s": s[6],
            "overhead_s": elapsed - solver_s, "res_stat": own[7], "res_eq": own[8], "res_ineq": own[9],
            "res_comp": own[10], "acados_status": float(code), "acados_calls": s[12], "acados_fallback": how,
        }
        if build_s is not None:
            stats["build_s"] = build_s
        return SolveResult(
            self.name, STATUS.get(code, f"status {code}"), code <= 0, Z, U, J, float(np.dot(n.in_w, J)),
            int(s[1]) if self.mode == "sqp" else 1, elapsed, lam_dyn, lam_u, lam_z, nu, stats,
        )
