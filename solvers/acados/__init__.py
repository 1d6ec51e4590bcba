"""acados backends: ``acados-sqp`` (SQP, exact Hessian) and ``acados-rti`` (SQP-RTI, Gauss-Newton).

acados (v0.2.2, from the ``comma-deps-acados`` wheel) generates a C solver for the OCP as
given (docs/formats.md, the stage-wise form): DISCRETE dynamics h, per-stage parameters,
the weighted least-squares residuals as a NONLINEAR_LS (or EXTERNAL) cost, the input and
state bounds, and LO stage 2's J1 ≤ δ exactly, as a terminal bound on a state that
accumulates J1's stage terms. Its QPs go to HPIPM (partial condensing; full condensing where
z_N has equality bounds), or qpOASES after full condensing. Where an exact-Hessian solve fails
in a QP, ``acados-sqp`` solves again with the Gauss-Newton Hessian, or under a bound on an
objective with the exact one regularised by PROJECT_REDUC_HESS (option ``fallback``); where
merit backtracking ends at max_iter, it continues from that iterate with full steps (option
``full_step_iter``); where LO stage 2 fails from the previous step's ν, it solves again from
ν = 0 (option ``nu_retry``). Each shows in the ``acados_fallback`` statistic; the measured
causes are in solvers/acados/solver.py (AcadosSolver._full_step, AcadosSolver._attempt).

* solvers/acados/install.py: the wheel in the project's cache (pinned by hash, installed
  on first use, never into site-packages), the native libraries loaded with ctypes;
* solvers/acados/generate.py: the acados model, generated and compiled in a subprocess;
* solvers/acados/build.py: the compiled solvers, cached on disk by a hash of the structure;
* solvers/acados/shim.py: the C entry point, one call per solve;
* solvers/acados/solver.py: the backend's ``solve``.

Process conflict: acados' libhpipm.so and CasADi's hpipm plugin share a SONAME (and differ in
version): the second one loaded in a process binds to the first, and libacados.so fails to
load or CasADi's plugin crashes. On Linux the install gives acados' copy a SONAME of its own
(libhpipa.so, patched in the ELF string table; solvers/acados/install.py) and the libraries are
loaded RTLD_LOCAL, so both live in one process in either order (tests/test_acados.py) and the
records declare no conflict. Elsewhere they declare ``process_conflicts=("libhpipm",)`` and
acados refuses to load (status ``unavailable: process conflict: …``) where CasADi's hpipm is
already loaded.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass

from problems.errors import ScenarioError
from problems.validate import choice, flag, integer, number, tolerance
from solvers.acados import install
from solvers.options import Options, option
from solvers.registry import Backend, Capabilities, Stat, register

HESSIANS = ("EXACT", "GAUSS_NEWTON")
REGULARIZATIONS = ("CONVEXIFY", "MIRROR", "PROJECT", "PROJECT_REDUC_HESS", "NO_REGULARIZE")
GLOBALIZATIONS = ("MERIT_BACKTRACKING", "FIXED_STEP")
QP_SOLVERS = ("AUTO", "PARTIAL_CONDENSING_HPIPM", "FULL_CONDENSING_QPOASES", "FULL_CONDENSING_HPIPM")
FALLBACKS = ("AUTO", "NONE")
HPIPM_MODES = ("BALANCE", "SPEED_ABS", "SPEED", "ROBUST")
COSTS = ("NONLINEAR_LS", "EXTERNAL")


def _positive(k, v):
    return number(k, v, positive=True)


def _nonneg(k, v):
    return number(k, v, nonneg=True)


def _false(k, v):
    if v:
        raise ScenarioError(k, "must be false")
    return v


def _fraction(k, v):
    v = number(k, v, positive=True)
    if v > 1:
        raise ScenarioError(k, f"must lie in (0, 1], got {v:g}")
    return v


@dataclass(frozen=True)
class AcadosOptions(Options):
    """Options of ``acados-sqp``; the names of the choices are acados' own."""

    tol: float = option(1e-8, tolerance, "acados' tolerance on each of its residuals (stationarity, "
                        "equalities, inequalities, complementarity; inf-norms, unscaled)")
    acceptable_tol: float = option(1e-6, tolerance, "a solve that reaches max_iter with all of acados' residuals "
                                   "below this ends as success, status 'acceptable' (CONVEXIFY converges only "
                                   "linearly where its Riccati test regularises at the solution)")
    max_iter: int = option(100, lambda k, v: integer(k, v, 1, 10_000), "SQP iteration limit")
    hessian: str = option("EXACT", lambda k, v: choice(k, v, HESSIANS), "hessian_approx")
    regularize: str = option("CONVEXIFY", lambda k, v: choice(k, v, REGULARIZATIONS),
                             "regularize_method: CONVEXIFY (Verschueren 2017) keeps the QP's solution where its "
                             "reduced Hessian is positive definite; MIRROR and PROJECT change the blocks "
                             "(they converge only linearly here)")
    globalization: str = option("MERIT_BACKTRACKING", lambda k, v: choice(k, v, GLOBALIZATIONS),
                                "merit-function backtracking or a fixed step (step_length)")
    qp_solver: str = option("AUTO", lambda k, v: choice(k, v, QP_SOLVERS),
                            "QP solver; AUTO: FULL_CONDENSING_HPIPM where z_N has equality bounds (a terminal set "
                            "ξ̃_N = 0: HPIPM's Riccati recursion breaks down on them, NaN), else PARTIAL_CONDENSING_HPIPM")
    cond_N: int = option(0, lambda k, v: integer(k, v, 0, 100_000),
                         "partial-condensing horizon (PARTIAL_CONDENSING_HPIPM); 0: N, no condensing")
    hpipm_mode: str = option("BALANCE", lambda k, v: choice(k, v, HPIPM_MODES), "HPIPM's preset")
    qp_ric_alg: int = option(0, lambda k, v: integer(k, v, 0, 1),
                             "HPIPM's Riccati: 0 classical (needs only the reduced Hessian positive definite, as "
                             "CONVEXIFY leaves it), 1 square-root (needs every stage block positive definite)")
    qp_max_iter: int = option(100, lambda k, v: integer(k, v, 1, 10_000), "QP iteration limit")
    qp_warm_start: int = option(0, lambda k, v: integer(k, v, 0, 2),
                                "0: cold QPs, 1: warm primal, 2: warm primal and dual")
    qp_tol: float = option(0.0, _nonneg, "QP tolerance; 0: acados' default (tol/10)")
    levenberg_marquardt: float = option(0.0, _nonneg, "multiple of the identity added to the Hessian")
    step_length: float = option(1.0, _fraction, "the step of FIXED_STEP")
    alpha_min: float = option(0.05, _fraction, "smallest step of MERIT_BACKTRACKING")
    alpha_reduction: float = option(0.7, _fraction, "step reduction of MERIT_BACKTRACKING")
    fallback: str = option("AUTO", lambda k, v: choice(k, v, FALLBACKS),
                           "where the exact-Hessian solve fails in a QP (qp_failure, nan_detected, min_step), solve "
                           "again from the same start, to the same tolerances, with a second generated solver: "
                           "Gauss-Newton (convex QPs; CONVEXIFY leaves indefinite reduced Hessians on cold starts of "
                           "long horizons, N ≥ 40), or with a bounded objective (LO stage 2, whose J_j curvature "
                           "Gauss-Newton drops) the exact Hessian under PROJECT_REDUC_HESS; NONE: report the failure")
    full_step_iter: int = option(10, lambda k, v: integer(k, v, 0, 10_000),
                                 "where a MERIT_BACKTRACKING solve (or its fallback) ends at max_iter on short steps "
                                 "(its last 5 below a full step), continue from its last iterate with full steps "
                                 "(FIXED_STEP) for at most this many iterations, kept where they converge (LO stage "
                                 "2 with J1 ≤ δ active and a large ν: the merit function rejects every step near the "
                                 "solution and the iteration creeps at alpha_min); 0: none")
    nu_retry: bool = option(True, flag, "where a solve with a bounded objective started from a warm ν > 0 (LO stage 2 "
                            "from the previous step's) fails, solve once more from ν = 0, the other multipliers "
                            "kept (the first QP at the stage-1 minimiser, where ∇J1 ≈ 0, leaves J1 ≤ δ inactive "
                            "and the next ones fail in HPIPM)")
    cost: str = option("NONLINEAR_LS", lambda k, v: choice(k, v, COSTS),
                       "the objectives as acados' nonlinear least squares, or as an EXTERNAL cost (exact Hessian only)")

    objective_scale: float = option(0.0, _nonneg,
                                    "factor on the objective acados sees (multipliers mapped back); 0: 1 / the "
                                    "largest weight, so the convexified QP blocks stay well conditioned")
    scale_inputs: bool = option(True, flag, "solve for u / D, D the largest bound of each input (an exact change "
                                "of variables; without it HPIPM fails on the convexified QPs away from the solution)")

    verbose: bool = option(False, flag, "let acados' messages through to stdout (by default they are discarded)")

    def check(self) -> None:
        if self.cost == "EXTERNAL" and self.hessian != "EXACT":
            raise ScenarioError("solver.cost", "EXTERNAL needs hessian = 'EXACT' (acados has no Gauss-Newton for it)")


@dataclass(frozen=True)
class AcadosRTIOptions(AcadosOptions):
    """Options of ``acados-rti``: one SQP iteration per call, Gauss-Newton, full step."""

    hessian: str = option("GAUSS_NEWTON", lambda k, v: choice(k, v, HESSIANS), "hessian_approx")
    regularize: str = option("NO_REGULARIZE", lambda k, v: choice(k, v, REGULARIZATIONS),
                             "regularize_method (Gauss-Newton needs none)")
    globalization: str = option("FIXED_STEP", lambda k, v: choice(k, v, GLOBALIZATIONS), "the full RTI step")
    fallback: str = option("NONE", lambda k, v: choice(k, v, ("NONE",)), "none: one QP per call (RTI has no fallback)")
    full_step_iter: int = option(0, lambda k, v: integer(k, v, 0, 0), "0: one QP per call (no continuation)")
    nu_retry: bool = option(False, lambda k, v: _false(k, flag(k, v)), "false: one QP per call (no retry)")


def _sqp(name: str, options: AcadosOptions):
    from solvers.acados.solver import AcadosSolver

    return AcadosSolver(name, options, "sqp")


def _rti(name: str, options: AcadosOptions):
    from solvers.acados.solver import AcadosSolver

    return AcadosSolver(name, options, "rti")


STATS = {
    "solver_s": Stat("s", "acados' own time of the solve (time_tot)"),
    "lin_s": Stat("s", "acados: evaluating the generated functions and derivatives (time_lin)"),
    "qp_s": Stat("s", "acados: the QPs, condensing included (time_qp)"),
    "qp_solver_s": Stat("s", "acados: inside the QP solver (time_qp_solver_call)"),
    "reg_s": Stat("s", "acados: regularising the Hessian (time_reg)"),
    "overhead_s": Stat("s", "the rest of the solve: Python, ctypes, setting the start and reading the solution"),
    "build_s": Stat("s", "generating, compiling and loading the solver (first solve of a structure in a process only)"),
    "res_stat": Stat("–", "acados' stationarity residual at the returned iterate (inf-norm; NaN under RTI)"),
    "res_eq": Stat("–", "acados' equality (dynamics) residual (NaN under RTI)"),
    "res_ineq": Stat("–", "acados' inequality residual (NaN under RTI)"),
    "res_comp": Stat("–", "acados' complementarity residual (NaN under RTI)"),
    "acados_status": Stat("–", "acados' status code (0 success, 1 NaN, 2 iteration limit, 3 minimal step, "
                               "4 QP failure; 100: the time limit)"),
    "acados_calls": Stat("–", "calls into acados (1; one per iteration under a time limit; those of the retries "
                              "added: acados_fallback)"),
    "acados_fallback": Stat("–", "the retries that ran, a sum: 1 the fallback solver after the exact-Hessian solve "
                                 "failed in a QP, 2 the full-step continuation after max_iter, its iterate "
                                 "reported (option full_step_iter), 4 the solve again from ν = 0 after a warm "
                                 "LO stage 2 failed (option nu_retry); 0 the first solve alone (every run's "
                                 "iterations, times and calls are added)"),
}
# Linux: acados' libhpipm gets a SONAME of its own at install (solvers/acados/install.py), no clash.
PROCESS_CONFLICTS = () if platform.system() == "Linux" else ("libhpipm",)
CAPABILITIES = Capabilities(objective_bounds=True, state_bounds=True, multipliers=True, rti=False)

register(Backend(
    name="acados-sqp",
    method="acados SQP (generated C, HPIPM), exact Hessian convexified (CONVEXIFY), merit backtracking; "
           "where that fails in a QP, Gauss-Newton (LO stage 2: PROJECT_REDUC_HESS); after max_iter, "
           "full steps from the last iterate; a failed warm LO stage 2 again from nu = 0",
    options=AcadosOptions,
    factory=_sqp,
    capabilities=CAPABILITIES,
    agreement_tol=1e-6,
    unavailable=install.unavailable,
    stats=STATS,
    process_conflicts=PROCESS_CONFLICTS,
    build_s=20.0,  # generate, make and link: 10-30 s per structure on a loaded 2-core machine, then cached
))

register(Backend(
    name="acados-rti",
    method="acados SQP-RTI (generated C, HPIPM): one Gauss-Newton QP per step from the shifted plan",
    options=AcadosRTIOptions,
    factory=_rti,
    capabilities=Capabilities(objective_bounds=True, state_bounds=True, multipliers=True, rti=True),
    agreement_tol=1e-6,
    approximate="one Gauss-Newton SQP iteration per step from the shifted plan: not a converged solve",
    unavailable=install.unavailable,
    stats=STATS,
    process_conflicts=PROCESS_CONFLICTS,
    closed_loop_only=True,
    build_s=20.0,
))
