"""The backend records: one declaration per backend holds everything about it.

A backend module (``solvers/<family>.py`` or a subpackage) declares its options
dataclass, its solver class and one :class:`Backend` record per backend name, passed
to :func:`register` at import. The modules of this package are imported on first use
of the registry (a module must import without its optional dependency: it says what it
needs in ``requires`` and imports it inside the solver). Every list, tolerance, label
and capability that the harness and the reports use comes from these records; result
files carry the record of the configuration that produced them (:meth:`Configuration.record`).

How to add a backend: docs/backends.md.
"""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from problems.errors import ScenarioError
from problems.ocp import OCP, Guess, Scalarization
from solvers.options import Options
from solvers.result import SolveResult


class Solver(Protocol):
    name: str

    def solve(self, ocp: OCP, x0: np.ndarray, P: np.ndarray, scal: Scalarization, guess: Guess) -> SolveResult: ...


@dataclass(frozen=True)
class Stat:
    """One key of SolveResult.stats: logged per closed-loop step as ``stat_<key>``."""

    unit: str
    meaning: str


@dataclass(frozen=True)
class Capabilities:
    """What a backend can express; a solve outside them returns an ``unsupported: …`` status."""

    objective_bounds: bool = True  # J_j ≤ δ_j: LO stage 2 (18b)
    state_bounds: bool = True  # lbx ≤ z_k ≤ ubx, terminal sets (Section V, path dynamics (39))
    multipliers: bool = True  # lam_dyn, lam_u, lam_z and ν of the solution
    rti: bool = False  # a real-time-iteration mode (a variant)
    terminal_inequality: bool = False  # OCP.terminal_inequality g(z_N, p_N) ≤ 0 (terminal = "lqr")

    def unsupported(self, ocp: OCP, scal: Scalarization) -> str | None:
        """The ``unsupported: <what>`` status of a problem outside these capabilities, or None."""
        lbx, ubx = ocp.state_bounds()
        if scal.bounds and not self.objective_bounds:
            return "unsupported: objective bounds"
        if not self.state_bounds and (np.any(np.isfinite(lbx)) or np.any(np.isfinite(ubx))):
            return "unsupported: state bounds"
        if ocp.terminal_inequality is not None and not self.terminal_inequality:
            return "unsupported: terminal inequality"
        return None


@dataclass(frozen=True)
class Variant:
    """A configuration of a backend with fixed options, labelled ``<backend>-<suffix>``."""

    suffix: str
    options: Mapping[str, Any]
    closed_loop_only: bool = False  # a mode that only makes sense from the previous step's plan
    approximate: str | None = None  # why its answer differs from the converged one by design


@dataclass(frozen=True)
class Backend:
    """Everything about one backend."""

    name: str
    method: str  # one line: the algorithm and how it is reached
    options: type[Options]
    factory: Callable[[str, Options], Solver]  # (name, options) -> solver
    capabilities: Capabilities = Capabilities()
    # Relative objective gap (f − f_ref)/max(1, |f_ref|) to the reference that counts as agreement.
    agreement_tol: float = 1e-6
    approximate: str | None = None  # why its converged answer differs from the exact problem's by design
    default: bool = True  # in the default comparison, the benchmark suites and `--solver all`
    not_default: str | None = None  # why not, when default is False
    requires: tuple[str, ...] = ()  # importable modules this backend needs (optional dependencies)
    unavailable: Callable[[], str | None] | None = None  # a further check: None, or why it cannot run here
    stats: Mapping[str, Stat] = field(default_factory=dict)
    variants: tuple[Variant, ...] = ()
    reference_options: Mapping[str, Any] | None = None  # set on the reference backend only
    # Closed-loop steps a comparison runs by default for a backend too slow for the whole run (None: all);
    # the report says so.
    compare_steps: int | None = None
    # Names of native libraries it loads that clash with another backend's in one process (e.g. two builds
    # of libhpipm); the comparison runs such backends in worker processes of their own.
    process_conflicts: tuple[str, ...] = ()
    closed_loop_only: bool = False  # a real-time-iteration backend: no converged single solves
    build_s: float = 0.0  # typical seconds to build code for a new problem structure (generated C), measured

    def availability(self) -> str | None:
        """None where the backend can run here, else why it cannot."""
        missing = [m for m in self.requires if importlib.util.find_spec(m) is None]
        if missing:
            return f"unavailable: {', '.join(missing)} not installed"
        return self.unavailable() if self.unavailable is not None else None

    def make(self, options: Mapping[str, Any] | None = None) -> Solver:
        """A solver with validated options (ScenarioError naming ``solver.<key>`` otherwise)."""
        reason = self.availability()
        if reason is not None:
            raise ScenarioError("--solver", f"{self.name} is not available here ({reason})")
        return self.factory(self.name, self.options.from_table(options, self.name))


@dataclass(frozen=True)
class Configuration:
    """A backend with options under a label: what a comparison runs and a result file names."""

    label: str
    backend: Backend
    options: Mapping[str, Any] = field(default_factory=dict)
    closed_loop_only: bool = False
    approximate: str | None = None

    @property
    def solver(self) -> str:
        return self.backend.name

    @property
    def agreement_tol(self) -> float:
        return self.backend.agreement_tol

    @property
    def is_reference(self) -> bool:
        """Whether this is the reference backend (at any options: its runs are what speed-ups divide)."""
        return self.backend.reference_options is not None

    def make(self, extra: Mapping[str, Any] | None = None) -> Solver:
        return self.backend.make({**self.options, **(extra or {})})

    def record(self, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The record a result file carries (docs/formats.md, ``backend_record``)."""
        b = self.backend
        options = b.options.from_table({**self.options, **(extra or {})}, b.name).as_dict()
        return {
            "name": b.name, "label": self.label, "method": b.method, "options": options,
            "agreement_tol": b.agreement_tol, "approximate": self.approximate or b.approximate,
            "reference": self.is_reference,
            "capabilities": {k: getattr(b.capabilities, k) for k in Capabilities.__dataclass_fields__},
            "stats": {k: {"unit": s.unit, "meaning": s.meaning} for k, s in b.stats.items()},
        }


_REGISTRY: dict[str, Backend] = {}
_DISCOVERED = False


def register(backend: Backend) -> Backend:
    """Add a backend record (a module's import does this; so can a test)."""
    if backend.name in _REGISTRY and _REGISTRY[backend.name] is not backend:
        raise ValueError(f"backend {backend.name!r} is registered twice")
    _REGISTRY[backend.name] = backend
    return backend


def _discover() -> None:
    global _DISCOVERED
    if _DISCOVERED:
        return
    _DISCOVERED = True
    import solvers

    for info in pkgutil.iter_modules(solvers.__path__):
        if info.name not in ("registry", "options", "result"):
            importlib.import_module(f"solvers.{info.name}")


def backends() -> dict[str, Backend]:
    """Every registered backend by name: the reference first, then in registration order."""
    _discover()
    return dict(sorted(_REGISTRY.items(), key=lambda item: item[1].reference_options is None))


def backend(name: str) -> Backend:
    found = backends().get(name)
    if found is None:
        raise ScenarioError("--solver", f"unknown solver {name!r} (available: {', '.join(labels())})")
    return found


def reference_backend() -> Backend:
    """The one backend whose record carries reference options."""
    refs = [b for b in backends().values() if b.reference_options is not None]
    if len(refs) != 1:
        raise RuntimeError(f"exactly one backend must carry reference_options, found {len(refs)}")
    return refs[0]


def reference() -> Configuration:
    """The reference configuration: the reference backend at its reference options (tight tolerance)."""
    b = reference_backend()
    return Configuration(b.name, b, dict(b.reference_options or {}))


def configurations_of(b: Backend) -> list[Configuration]:
    return [Configuration(b.name, b, closed_loop_only=b.closed_loop_only)] + [
        Configuration(f"{b.name}-{v.suffix}", b, dict(v.options), v.closed_loop_only, v.approximate)
        for v in b.variants]


def labels() -> list[str]:
    """Every label accepted as a solver name: the backends and their variants."""
    return [c.label for b in backends().values() for c in configurations_of(b)]


def configuration(label: str) -> Configuration:
    """The configuration of a backend name or a variant label (``sqp-piqp-rti``)."""
    for b in backends().values():
        for c in configurations_of(b):
            if c.label == label:
                return c
    raise ScenarioError("--solver", f"unknown solver {label!r} (available: {', '.join(labels())})")


def configurations(names: list[str] | None = None) -> list[Configuration]:
    """The named labels; by default every available default backend with its variants."""
    if names is not None:
        return [configuration(n) for n in names]
    return [c for b in backends().values() if b.default and b.availability() is None for c in configurations_of(b)]


def available_labels() -> list[str]:
    """The labels whose backend can run here."""
    return [c.label for b in backends().values() if b.availability() is None for c in configurations_of(b)]


def make_solver(label: str, options: Mapping[str, Any] | None = None) -> Solver:
    """A solver by backend name or variant label; ``options`` are the scenario's ``[solver]`` table."""
    return configuration(label).make(options)


def tight_options(config: Configuration) -> dict[str, Any]:
    """The configuration's options at the reference's tolerance, where its backend has a ``tol`` option."""
    tol = (reference_backend().reference_options or {}).get("tol")
    return {"tol": tol} if tol is not None and config.backend.options.has("tol") else {}
