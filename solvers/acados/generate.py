"""Code generation and build of one acados solver, run in a subprocess of its own.

``python solvers/acados/generate.py SPEC.json OUTDIR`` (a script: it imports nothing of the
project) reads the problem's structure (the
OCP's CasADi functions serialised, dimensions, bounds, the bounded objectives and the
solver options; written by :func:`solvers.acados.build.solver_library`), builds the
``AcadosOcp``, lets acados render its C templates, compiles the solver with ``make``
and links the project's C shim (``OUTDIR/mompc_shim.c``, from solvers/acados/shim.py) with
it into one shared library, ``OUTDIR/libmompc_acados.so``.

It runs apart from the benchmark's process because acados' Python package prints to
stdout and calls ``os.chdir`` and ``os.system`` while it generates, and because it
imports from the wheel's folder: here nothing of that reaches the caller, whose own
casadi stays the only one loaded. The acados model of the OCP (docs/formats.md, the
stage-wise form), as this module writes it:

* state x = (z, a_j for each bounded objective j), input v = u / D (D: the input scale,
  solvers/acados/build.py), parameters per stage q = (p_k, c, W_1,k … W_m,k,
  W_1,N … W_m,N [, g, e_k, p_k+1]): the weights, the scalarisation and the scales are
  parameters, so one build serves every weight and every WS/LO solve of a structure;
* DISCRETE dynamics z⁺ = F(z, u) and, for a bounded J_j, a_j⁺ = a_j + g_j (ℓ_j(z, u, p_k)
  + e_k ℓ_j,N(F(z, u), p_k+1)), e_k = 1 on stage N−1 only: a_j accumulates J_j's stage terms
  and, on the last step, its terminal term, so a_j,N = g_j J_j (a_0 = 0 is part of x̂);
  tf = N, so acados' stage-cost factor tf/N is 1;
* cost NONLINEAR_LS with y = (√(c_i W_i,k) ∘ r_i)_i, W = 2I, yref = 0 (0.5‖y‖²_W is
  Σ c_i J_i's stage term; the terminal one likewise), or EXTERNAL with the same sum;
* J_j ≤ δ_j exactly, as the terminal state bound a_j,N ≤ g_j δ_j (a box constraint, which
  CONVEXIFY's dual correction handles; a nonlinear terminal constraint it does not), whose
  multiplier gives ν_j of L = f + ν (J_j − δ_j);
* z_0 = x̂ as the stage-0 bounds on every component; input bounds on every stage; the
  finite state bounds on stages 1 … N−1, the finite terminal bounds on stage N, those with
  lb = ub declared equalities (:func:`_terminal_equalities`).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

INF = 1e10  # acados' ACADOS_INFTY: a bound this large is none
# max_iter is set per solve (solvers/acados/shim.py), but acados sizes its per-iteration statistics by the
# max_iter it is created with and writes them unchecked: built with its default (100), a solve with
# max_iter = 300 wrote past them and crashed the process. Built with the option's upper bound (AcadosOptions).
MAX_ITER = 10_000


def _finite(lb, ub):
    import numpy as np

    lb, ub = np.asarray(lb, float), np.asarray(ub, float)
    idx = np.nonzero(np.isfinite(lb) | np.isfinite(ub))[0]
    return idx, np.where(np.isfinite(lb[idx]), lb[idx], -INF), np.where(np.isfinite(ub[idx]), ub[idx], INF)


def build_ocp(spec: dict):
    """The AcadosOcp of a spec (see the module's docstring)."""
    import casadi as ca
    import numpy as np
    from acados_template import AcadosModel, AcadosOcp

    N, nx, nu, npar = spec["N"], spec["nx"], spec["nu"], spec["np"]
    nr, nrN = spec["nr"], spec["nrN"]
    no = len(nr)
    bounded = spec["bounded"]
    opts = spec["options"]
    dyn = ca.Function.deserialize(spec["dynamics"])
    res = [ca.Function.deserialize(s) for s in spec["stage_residuals"]]
    resN = [ca.Function.deserialize(s) for s in spec["terminal_residuals"]]

    z, v = ca.SX.sym("z", nx), ca.SX.sym("v", nu)
    D = np.asarray(spec["u_scale"], float)
    u = D * v  # the model's input is v = u / D (see solvers/acados/build.py, input scaling)
    a = ca.SX.sym("a", len(bounded))
    p = ca.SX.sym("p", npar)
    c = ca.SX.sym("c", no)
    W = [ca.SX.sym(f"W{i}", nr[i]) for i in range(no)]
    WN = [ca.SX.sym(f"WN{i}", nrN[i]) for i in range(no)]
    r = [f(z, u, p) for f in res]
    rN = [f(z, p) for f in resN]
    stage_terms = [ca.dot(W[i] * r[i], r[i]) for i in range(no)]
    terminal_terms = [ca.dot(WN[i] * rN[i], rN[i]) for i in range(no)]
    extra, growth = [], []
    if bounded:
        g = ca.SX.sym("g", len(bounded))  # the scale of each accumulator (and so of its bound)
        e = ca.SX.sym("e")  # 1 on stage N−1, where the terminal term joins the accumulator, else 0
        p_next = ca.SX.sym("p_next", npar)  # p_{k+1}: the terminal residual's parameters on stage N−1
        extra = [g, e, p_next]
        z_next = dyn(z, u)
        for k, j in enumerate(bounded):
            r_next = resN[j](z_next, p_next)
            growth.append(a[k] + g[k] * (stage_terms[j] + e * ca.dot(WN[j] * r_next, r_next)))
    q = ca.vertcat(p, c, *W, *WN, *extra)

    model = AcadosModel()
    model.name = spec["name"]
    model.x = ca.vertcat(z, a)
    model.u = v
    model.p = q
    model.disc_dyn_expr = ca.vertcat(dyn(z, u), *growth)

    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.parameter_values = np.zeros(q.numel())
    if opts["cost"] == "NONLINEAR_LS":
        y = ca.vertcat(*[ca.sqrt(c[i] * W[i]) * r[i] for i in range(no)])
        yN = ca.vertcat(*[ca.sqrt(c[i] * WN[i]) * rN[i] for i in range(no)])
        model.cost_y_expr = model.cost_y_expr_0 = y
        model.cost_y_expr_e = yN
        ocp.cost.cost_type = ocp.cost.cost_type_0 = ocp.cost.cost_type_e = "NONLINEAR_LS"
        ocp.cost.W = ocp.cost.W_0 = 2.0 * np.eye(y.numel())
        ocp.cost.W_e = 2.0 * np.eye(yN.numel())
        ocp.cost.yref = ocp.cost.yref_0 = np.zeros(y.numel())
        ocp.cost.yref_e = np.zeros(yN.numel())
    else:  # external: the weighted sum itself, exact Hessian only
        model.cost_expr_ext_cost = model.cost_expr_ext_cost_0 = sum(c[i] * stage_terms[i] for i in range(no))
        model.cost_expr_ext_cost_e = sum(c[i] * terminal_terms[i] for i in range(no))
        ocp.cost.cost_type = ocp.cost.cost_type_0 = ocp.cost.cost_type_e = "EXTERNAL"

    nxa = nx + len(bounded)
    cons = ocp.constraints
    cons.x0 = np.zeros(nxa)  # z_0 = x̂ (and a_0 = 0): bounds on every component of stage 0, set per solve
    cons.idxbu = np.arange(nu)
    cons.lbu = np.asarray(spec["lbu"], float) / D
    cons.ubu = np.asarray(spec["ubu"], float) / D
    idx, lb, ub = _finite(spec["lbx"], spec["ubx"])
    if len(idx):
        cons.idxbx, cons.lbx, cons.ubx = idx, lb, ub
    idx, lb, ub = _finite(spec["lbx_N"], spec["ubx_N"])
    # a_j,N = g_j J_j ≤ g_j δ_j: a bound on the terminal state, set per solve with the lower bound −g_j δ_j
    # (never active: J_j ≥ 0). A bound of ±1e10 there stalls HPIPM.
    idx = np.concatenate([idx, nx + np.arange(len(bounded))]).astype(int)
    lb = np.concatenate([lb, np.full(len(bounded), -INF)])
    ub = np.concatenate([ub, np.full(len(bounded), INF)])
    if len(idx):
        cons.idxbx_e, cons.lbx_e, cons.ubx_e = idx, lb, ub

    so = ocp.solver_options
    so.tf = float(N)  # acados scales stage costs by tf/N: 1
    so.integrator_type = "DISCRETE"
    so.nlp_solver_type = "SQP_RTI" if opts["mode"] == "rti" else "SQP"
    so.hessian_approx = opts["hessian"]
    so.regularize_method = opts["regularize"]
    so.globalization = opts["globalization"]
    so.qp_solver = opts["qp_solver"]
    if opts["qp_solver"] == "PARTIAL_CONDENSING_HPIPM":
        so.qp_solver_cond_N = opts["cond_N"] or N
    so.hpipm_mode = opts["hpipm_mode"]
    so.qp_solver_ric_alg = opts["qp_ric_alg"]
    so.qp_solver_iter_max = opts["qp_max_iter"]
    so.nlp_solver_max_iter = MAX_ITER
    so.qp_solver_warm_start = opts["qp_warm_start"]
    if opts["qp_tol"] > 0:  # max_iter and tol are set per solve (solvers/acados/shim.py)
        so.qp_tol = opts["qp_tol"]
    so.levenberg_marquardt = opts["levenberg_marquardt"]
    so.nlp_solver_step_length = opts["step_length"]
    so.alpha_min = opts["alpha_min"]
    so.alpha_reduction = opts["alpha_reduction"]
    so.print_level = 0
    so.ext_fun_compile_flags = "-O2"
    return ocp


def _terminal_equalities(source: Path, ocp) -> None:
    """Declare the terminal bounds with lbx_e = ubx_e as equalities (nbxe, idxbxe on stage N).

    acados' template does so for stage 0 only; HPIPM's interior point treats a bound pair of
    zero width that is not declared an equality as two inequalities and breaks down (NaN), as it
    does on the terminal sets of Section V (ξ̃_N = 0). The generated source is patched where the
    template sets stage 0's.
    """
    import numpy as np

    lb, ub = np.asarray(ocp.constraints.lbx_e, float), np.asarray(ocp.constraints.ubx_e, float)
    equal = [int(j) for j in np.nonzero((lb == ub) & (np.abs(lb) < INF))[0]] if lb.size else []
    if not equal:
        return
    text = source.read_text()
    dims_at = text.find("    nbxe[0] = ")
    model_at = text.find('    free(idxbxe_0);\n')
    if dims_at < 0 or model_at < 0:
        raise SystemExit("cannot declare the terminal equalities: the generated solver is not laid out as expected")
    dims_line = f"    nbxe[N] = {len(equal)};\n"
    values = ", ".join(str(j) for j in equal)
    model_lines = (f"    int idxbxe_e[{len(equal)}] = {{{values}}};\n"
                   '    ocp_nlp_constraints_model_set(nlp_config, nlp_dims, nlp_in, N, "idxbxe", idxbxe_e);\n')
    model_at += len('    free(idxbxe_0);\n')
    text = text[:model_at] + model_lines + text[model_at:]
    text = text[:dims_at] + dims_line + text[dims_at:]
    source.write_text(text)


def main(spec_path: str, out_dir: str) -> None:
    spec = json.loads(Path(spec_path).read_text())
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sink = io.StringIO()
    # acados' Python package prints (version warnings, "rendered …"); none of it is wanted on stdout.
    with contextlib.redirect_stdout(sink):
        import casadi

        real_casadi = casadi.__file__
        # The wheel's Python package lives in <cache>/acados; <cache> itself (with its slim casadi) never
        # goes on sys.path, and the folder goes last, behind the real casadi's site-packages.
        sys.path.append(os.path.dirname(os.environ["ACADOS_PYTHON_INTERFACE_PATH"]))
        from acados_template import AcadosOcpSolver

        assert casadi.__file__ == real_casadi, "acados_template replaced casadi"
        ocp = build_ocp(spec)
        ocp.code_export_directory = str(out / "c_generated_code")
        ocp.acados_include_path = os.path.join(os.environ["ACADOS_SOURCE_DIR"], "include")
        ocp.acados_lib_path = os.path.join(os.environ["ACADOS_SOURCE_DIR"], "lib")
        cwd = os.getcwd()
        os.chdir(out)
        try:
            AcadosOcpSolver.generate(ocp, json_file=str(out / "acados_ocp.json"))
        finally:
            os.chdir(cwd)
    t_gen = time.perf_counter() - t0
    code = Path(ocp.code_export_directory)
    _terminal_equalities(code / f"acados_solver_{spec['name']}.c", ocp)
    make = os.environ.get("MAKE") or shutil.which("make") or "make"
    cc = os.environ.get("CC") or "gcc"
    env = dict(os.environ, CC=cc)
    run = dict(cwd=code, capture_output=True, text=True, timeout=600, env=env)
    proc = subprocess.run([make, f"-j{min(4, os.cpu_count() or 1)}", f"CC={cc}", "ocp_shared_lib"], **run)
    if proc.returncode != 0:
        raise SystemExit(f"make failed: {(proc.stderr or proc.stdout).strip().splitlines()[-1:]}")
    shim = out / "mompc_shim.c"  # written by the caller (solvers/acados/shim.py)
    objects = sorted(str(p) for p in code.rglob("*.o"))
    inc = os.path.join(os.environ["ACADOS_SOURCE_DIR"], "include")
    lib = os.path.join(os.environ["ACADOS_SOURCE_DIR"], "lib")
    cmd = [cc, "-O2", "-fPIC", "-shared", "-o", str(out / "libmompc_acados.so"), str(shim), *objects,
           f"-I{code}", f"-I{inc}", f"-I{inc}/acados", f"-I{inc}/blasfeo/include", f"-I{inc}/hpipm/include",
           f"-L{lib}", "-lacados", "-lhpipm", "-lblasfeo"]
    if spec["options"]["qp_solver"] == "FULL_CONDENSING_QPOASES":
        cmd.append("-lqpOASES_e")
    cmd.append("-lm")
    proc = subprocess.run(cmd, **run)
    if proc.returncode != 0:
        raise SystemExit(f"linking the shim failed: {(proc.stderr or proc.stdout).strip()[-2000:]}")
    (out / "build.json").write_text(json.dumps({"generate_s": t_gen, "build_s": time.perf_counter() - t0}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
