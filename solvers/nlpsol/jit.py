"""An nlpsol whose NLP functions run as compiled C, kept in the project's on-disk cache.

CasADi's own ``jit`` option compiles the NLP functions (the objective, the constraints, their
derivatives, the Lagrangian Hessian) at every construction and leaves its temporary files in
the working directory; for these NLPs that is 10-60 s of gcc per build. Instead:

1. build the nlpsol on the SX NLP and take the functions it made for itself (``get_function``:
   ``nlp_f``, ``nlp_grad_f``, ``nlp_jac_g``, ``nlp_hess_l``, … as the plugin wants them);
2. generate them, with the NLP itself under the name ``nlp``, as one C file;
3. compile it once into solvers.compiled's cache folder (named by a hash of the source, the
   flags and the CasADi version; written under a temporary name and renamed);
4. build the nlpsol from that library: CasADi finds each function there by name.

Without a C compiler the SX nlpsol is returned (uncompiled, as solvers.compiled does).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

from solvers.compiled import cache_dir

# -O1: the Hessian's C is megabytes; -O2 compiles 2-3× longer for a few per cent at run time.
FLAGS = ("-O1", "-fPIC", "-shared")


def compiled_nlpsol(name: str, plugin: str, problem: dict, opts: dict) -> ca.Function:
    """``ca.nlpsol(name, plugin, problem, opts)`` with its functions compiled (cached on disk)."""
    solver = ca.nlpsol(name, plugin, problem, opts)
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        return solver
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / f"nlp_{plugin}.c"
        generator = ca.CodeGenerator(source.name, {"with_header": False})
        generator.add(ca.Function("nlp", [problem["x"], problem["p"]], [problem["f"], problem["g"]],
                                  ["x", "p"], ["f", "g"]))
        for function in solver.get_function():
            generator.add(solver.get_function(function))
        generator.generate(f"{tmp}{os.sep}")
        library = _library(compiler, source)
    if library is None:
        return solver
    return ca.nlpsol(name, plugin, str(library), {**opts, "expand": False})


def _library(compiler: str, source: Path) -> Path | None:
    """The cached library of ``source``, compiled on a miss; None where compiling fails."""
    text = source.read_bytes()
    key = hashlib.sha256(text + " ".join(FLAGS).encode() + ca.__version__.encode()).hexdigest()[:32]
    folder = cache_dir() / "compiled"
    library = folder / f"{source.stem}_{key}.so"
    if library.is_file():
        return library
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            built = Path(tmp) / library.name
            subprocess.run([compiler, *FLAGS, str(source), "-o", str(built), "-lm"], check=True,
                           capture_output=True, timeout=1800)
            os.replace(built, library)
    except (OSError, subprocess.SubprocessError):
        return None
    return library
