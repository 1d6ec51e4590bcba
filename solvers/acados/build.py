"""Generated acados solvers, built once per problem structure and kept in the on-disk cache.

A solver is named by a hash of everything its code depends on: the OCP's CasADi
functions (serialised), the dimensions, the bounds, the bounded objectives, the options
that are compiled in, the acados wheel, the casadi version, and the generator's and the
shim's source. It lives in ``<cache>/acados-solvers/<hash>/libmompc_acados.so`` (with the
generated C beside it); building writes a temporary folder that is renamed when complete,
under a lock, so a killed or concurrent build never leaves half a solver. Only the first
solve of a structure pays the build (reported as the ``build_s`` statistic).

The shim also evaluates the objectives J_i at the solution (and, for LO, the accumulators' start)
with CasADi functions of the OCP's own (solvers/acados/solver.py, _terms_functions): generated as C
and compiled beside the solvers, ``<cache>/acados-solvers/terms-<hash>.so``, named by a hash of the
serialised functions, the flags, the casadi version and the compiler; the shim calls them directly.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from problems.ocp import OCP
from solvers.acados import install
from solvers.acados.shim import SHIM_C
from solvers.compiled import CFLAGS, cache_dir

LIBRARY = "libmompc_acados.so"
BUILD_TIMEOUT_S = 900
GENERATOR = Path(__file__).with_name("generate.py")


class BuildError(RuntimeError):
    """The solver could not be generated or compiled (the message says where)."""


def _list(a: np.ndarray | None) -> list | None:
    return None if a is None else [float(v) for v in np.asarray(a, dtype=float).ravel()]


def spec(ocp: OCP, bounded: tuple[int, ...], compiled: dict) -> dict:
    """Everything the generated code depends on (JSON): see solvers/acados/generate.py."""
    lbN, ubN = ocp.terminal_bounds
    return {
        "N": ocp.N, "nx": ocp.nx, "nu": ocp.nu, "np": ocp.np_stage,
        "nr": [int(o.stage_weight.shape[1]) for o in ocp.objectives],
        "nrN": [int(len(o.terminal_weight)) for o in ocp.objectives],
        "dynamics": ocp.dynamics.serialize(),
        "stage_residuals": [o.stage_residual.serialize() for o in ocp.objectives],
        "terminal_residuals": [o.terminal_residual.serialize() for o in ocp.objectives],
        "lbu": _list(ocp.lbu), "ubu": _list(ocp.ubu), "lbx": _list(ocp.lbx), "ubx": _list(ocp.ubx),
        "lbx_N": _list(lbN), "ubx_N": _list(ubN),
        "bounded": list(bounded), "options": compiled, "u_scale": _list(input_scale(ocp, compiled)),
    }


def input_scale(ocp: OCP, compiled: dict) -> np.ndarray:
    """D of the model's input v = u / D: the largest finite bound of each input (1 where none), or ones.

    Forces of ±500 N against path speeds of 2 m/s leave the convexified Hessian blocks so badly
    scaled that HPIPM's factorisation breaks down (NaN) away from the solution; in units of their
    ranges the same problem solves. An exact change of variables: the solution, the objective
    and the multipliers are mapped back (lam_u = lam_v / D).
    """
    if not compiled.get("scale_inputs", True):
        return np.ones(ocp.nu)
    lo = np.where(np.isfinite(ocp.lbu), np.abs(ocp.lbu), 0.0)
    m = np.fmax(lo, np.where(np.isfinite(ocp.ubu), np.abs(ocp.ubu), 0.0))
    return np.where(m > 0, m, 1.0)


def _key(s: dict) -> str:
    h = hashlib.sha256()
    h.update(json.dumps(s, sort_keys=True).encode())
    for part in (install.VERSION, ca.__version__, GENERATOR.read_text(), SHIM_C, install.compiler()):
        h.update(b"\0" + part.encode())
    return h.hexdigest()[:20]


def solver_library(ocp: OCP, bounded: tuple[int, ...], compiled: dict) -> tuple[Path, dict, float | None]:
    """(library, spec, seconds spent building it here, or None when it came from the cache)."""
    s = spec(ocp, bounded, compiled)
    key = _key(s)
    s["name"] = f"mompc_{key}"
    root = cache_dir() / "acados-solvers"
    folder = root / key
    library = folder / LIBRARY
    if library.is_file():
        return library, s, None
    started = time.perf_counter()
    try:
        root.mkdir(parents=True, exist_ok=True)
        with install._lock(root / f".{key}.lock"):
            if not library.is_file():
                _build(s, folder)
    except OSError as exc:
        raise BuildError(f"cannot write the solver cache {root} ({exc})") from None
    return library, s, time.perf_counter() - started


def _build(s: dict, folder: Path) -> None:
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    try:
        (tmp / "spec.json").write_text(json.dumps(s))
        (tmp / "mompc_shim.c").write_text(SHIM_C.replace("MODEL", s["name"]).replace("MACRO", s["name"].upper()))
        env = dict(os.environ, **install.environment(), CC=install.compiler())
        try:
            proc = subprocess.run([sys.executable, str(GENERATOR), str(tmp / "spec.json"), str(tmp)],
                                  capture_output=True, text=True, timeout=BUILD_TIMEOUT_S, env=env, cwd=tmp)
        except subprocess.TimeoutExpired:
            raise BuildError(f"building the acados solver took over {BUILD_TIMEOUT_S} s") from None
        if proc.returncode != 0 or not (tmp / LIBRARY).is_file():
            tail = [ln for ln in (proc.stderr or proc.stdout or "").strip().splitlines() if ln.strip()][-1:]
            raise BuildError(f"building the acados solver failed: {tail[0][:300] if tail else 'no output'}")
        os.rename(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def terms_library(functions: tuple[ca.Function, ...]) -> Path:
    """``functions`` generated as C and compiled into one library (the on-disk cache; built on a miss), whose
    symbols ``<name>`` and ``<name>_work`` the shim calls."""
    h = hashlib.sha256()
    for part in (*(f.serialize() for f in functions), " ".join(CFLAGS), ca.__version__, install.compiler()):
        h.update(b"\0" + part.encode())
    root = cache_dir() / "acados-solvers"
    library = root / f"terms-{h.hexdigest()[:20]}.so"
    if library.is_file():
        return library
    try:
        root.mkdir(parents=True, exist_ok=True)
        with install._lock(root / f".{library.stem}.lock"), tempfile.TemporaryDirectory(dir=root) as tmp:
            if library.is_file():
                return library
            source = Path(tmp) / "acados_terms.c"
            generator = ca.CodeGenerator(source.name, {"with_header": False})
            for fun in functions:
                generator.add(fun)
            generator.generate(f"{tmp}{os.sep}")
            built = Path(tmp) / library.name
            proc = subprocess.run([install.compiler(), *CFLAGS, str(source), "-o", str(built), "-lm"],
                                  capture_output=True, text=True, timeout=600)
            if proc.returncode != 0:
                raise BuildError(f"compiling the objective terms failed: {(proc.stderr or proc.stdout).strip()[-300:]}")
            os.replace(built, library)
    except OSError as exc:
        raise BuildError(f"cannot write the solver cache {root} ({exc})") from None
    except subprocess.TimeoutExpired:
        raise BuildError("compiling the objective terms took over 600 s") from None
    return library
