"""One way to call CasADi functions from the backends, and one cache of each kind.

* :class:`Compiled` calls a CasADi function through preallocated buffers (no DM is
  made per call): inputs are numpy arrays read column-major, as CasADi stores
  matrices, outputs come back dense. With ``jit=True`` the function is generated as C,
  compiled once and loaded from the on-disk cache (below); without a C compiler it
  runs in CasADi's virtual machine and ``compiled`` says so.
* The **on-disk cache** of compiled code: ``$MOMPC_CACHE_DIR`` if set, else
  ``$XDG_CACHE_HOME/mompc-bench`` (``~/.cache/mompc-bench``), subfolder ``compiled/``.
  A library is named by a hash of the serialised function, the compiler flags and the
  CasADi version, so a changed function never loads stale code; files are written
  under a temporary name and renamed, so a killed build leaves nothing half-written.
* The **in-memory cache** :func:`per_ocp` holds what a backend builds for one OCP
  (NLP solvers, compiled sweeps, QP patterns), keyed weakly on the OCP: the entries go
  when the problem does. Values must not refer to the OCP itself, or it never goes.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import weakref
from pathlib import Path
from typing import Any, Callable, Sequence

import casadi as ca
import numpy as np

CFLAGS = ("-O2", "-fPIC", "-shared")


def cache_dir() -> Path:
    """The project's cache folder (created on demand by its users)."""
    root = os.environ.get("MOMPC_CACHE_DIR")
    if root:
        return Path(root)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mompc-bench"


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def compile_function(fun: ca.Function) -> ca.Function | None:
    """``fun`` as compiled C from the on-disk cache (built on a miss); None without a working compiler."""
    cc = _compiler()
    if cc is None:
        return None
    key = hashlib.sha256(fun.serialize().encode() + " ".join(CFLAGS).encode() + ca.__version__.encode()).hexdigest()[:32]
    folder = cache_dir() / "compiled"
    library = folder / f"{fun.name()}_{key}.so"
    if not library.is_file():
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=folder) as tmp:
                source = Path(tmp) / f"{fun.name()}.c"
                generator = ca.CodeGenerator(source.name, {"with_header": False})
                generator.add(fun)
                generator.generate(f"{tmp}{os.sep}")
                built = Path(tmp) / library.name
                subprocess.run([cc, *CFLAGS, str(source), "-o", str(built), "-lm"], check=True,
                               capture_output=True, timeout=600)
                os.replace(built, library)
        except (OSError, subprocess.SubprocessError):
            return None
    return ca.external(fun.name(), str(library))


class Compiled:
    """A CasADi function of several inputs and outputs called through its buffers.

    ``inputs``/``outputs`` are symbolic (SX or MX) expressions; the outputs are
    densified. Call with one array per input (any shape whose column-major ravel is the
    input's); get one dense (rows, columns) array per output, or write into ``out``.
    """

    def __init__(self, name: str, inputs: Sequence[Any], outputs: Sequence[Any], jit: bool = False,
                 cse: bool = True) -> None:
        fun = ca.Function(name, list(inputs), [ca.densify(o) for o in outputs], {"cse": cse})
        compiled = compile_function(fun) if jit else None
        self.compiled = compiled is not None
        self.function = compiled or fun
        self._bind()

    def copy(self) -> "Compiled":
        """The same function with buffers of its own (for callers that keep outputs between calls)."""
        other = object.__new__(Compiled)
        other.compiled, other.function = self.compiled, self.function
        other._bind()
        return other

    def _bind(self) -> None:
        self._buffer, self._eval = self.function.buffer()
        self._args = [np.zeros(self.function.nnz_in(i)) for i in range(self.function.n_in())]
        self._res = [np.zeros(self.function.nnz_out(i)) for i in range(self.function.n_out())]
        self.shapes = [(self.function.size1_out(i), self.function.size2_out(i)) for i in range(self.function.n_out())]
        for i, a in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buffer.set_res(i, memoryview(r))

    def _load(self, args: Sequence[np.ndarray | float]) -> None:
        # ndarray's own assignment: a third of np.copyto's cost (its dispatch) on these sizes. Flat arrays and
        # floats (the common case) go in as they are, anything else column-major.
        for slot, value in zip(self._args, args):
            flat = type(value) is float or (type(value) is np.ndarray and value.ndim == 1)
            slot[...] = value if flat else np.ravel(value, order="F")

    def __call__(self, *args: np.ndarray | float) -> list[np.ndarray]:
        self._load(args)
        self._eval()
        return [r.reshape(shape, order="F").copy() for r, shape in zip(self._res, self.shapes)]

    def flat(self, *args: np.ndarray | float) -> list[np.ndarray]:
        """The outputs as flat column-major vectors (views of the buffers: copy to keep)."""
        self._load(args)
        self._eval()
        return self._res

    def flat_buffers(self) -> list[np.ndarray]:
        """The output buffers that ``flat`` writes and returns (fixed for this object's life)."""
        return self._res


def compiled_or_inlined(build: Callable[[bool], "Compiled"], jit: bool) -> "Compiled":
    """``build(True)`` (a form written for C: calls of small functions) where it compiles, else ``build(False)``
    (stages inlined): without a working compiler the call form runs slower in CasADi's virtual machine (the SQP's
    evaluation at paper-ws: 550 µs against 393 µs)."""
    if jit:
        f = build(True)
        if f.compiled:
            return f
    return build(False)


_PER_OCP: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()


def per_ocp(ocp: Any, key: Any, build: Callable[[], Any]) -> Any:
    """What ``build()`` makes for this OCP and key, built once while the OCP lives."""
    entries = _PER_OCP.setdefault(ocp, {})
    if key not in entries:
        entries[key] = build()
    return entries[key]
