"""Scenario files (TOML): parsing and validation into one frozen :class:`Scenario`.

Every key is optional unless marked; unknown sections or keys are errors. The
format is documented for users in ``docs/formats.md``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path as FsPath
from typing import Any

from problems.errors import ScenarioError
from problems.paths import Path, make_path
from problems.presets import (
    CONVENTION_PRESETS,
    DEFAULT_WEIGHTS,
    FORCE_MAX,
    SDDOT_MAX,
    SWITCH_CHOICES,
    WEIGHT_PRESETS,
    Conventions,
    Weights,
)
from problems.vehicle import Vehicle, make_vehicle

# Default ε of the LO relaxation (20), relative to J1*: δ = J1* (1 + epsilon_rel).
DEFAULT_EPSILON_REL = 0.01

SECTIONS = ("vehicle", "path", "mpc", "bounds", "initial", "sim", "solver")
MPC_KEYS = (
    "horizon", "dt", "formulation", "conventions", *SWITCH_CHOICES, "weights",
    "Q1", "Q2", "P1", "P2", "R1", "R2", "beta", "K", "alpha", "epsilon", "epsilon_rel", "u_ref",
)


@dataclass(frozen=True)
class Scenario:
    """One MOMPC path-following problem with its closed-loop settings."""

    vehicle: Vehicle
    path: Path
    horizon: int
    dt: float
    formulation: str  # "ws" | "lo"
    conventions_name: str
    conventions: Conventions
    weights_name: str
    weights: Weights
    force_max: tuple[float, float, float]
    initial_state: tuple[float, ...]
    initial_s: float
    duration: float
    initial_sdot: float = 0.0  # ṡ(0) under the path dynamics (39)
    sddot_max: float = SDDOT_MAX  # |s̈| bound under (39)
    beta: float = 1.0
    K: tuple[float, float, float] = (1.0, 1.0, 1.0)
    alpha: float | None = None  # a fixed WS weight replacing the logistic rule (15)
    epsilon: float | None = None  # absolute ε of (20)
    epsilon_rel: float | None = None  # ε relative to J1*
    u_ref: float = 1.0
    solver_options: dict[str, Any] = field(default_factory=dict)
    name: str = "scenario"

    @property
    def steps(self) -> int:
        return max(1, round(self.duration / self.dt))

    def lo_delta(self, J1_star: float) -> float:
        """δ = J1* + ε of (20)-(22)."""
        if self.epsilon is not None:
            return J1_star + self.epsilon
        rel = DEFAULT_EPSILON_REL if self.epsilon_rel is None else self.epsilon_rel
        return J1_star + rel * abs(J1_star)

    def with_(self, **changes: Any) -> "Scenario":
        return replace(self, **changes)


def _number(key: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(key, f"must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ScenarioError(key, f"must be finite, got {value}")
    if positive and value <= 0:
        raise ScenarioError(key, f"must be > 0, got {value:g}")
    if nonneg and value < 0:
        raise ScenarioError(key, f"must be >= 0, got {value:g}")
    return value


def _vector(key: str, value: Any, n: int, **kw: bool) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise ScenarioError(key, f"must be a list of {n} numbers")
    return tuple(_number(key, v, **kw) for v in value)


def _choice(key: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ScenarioError(key, f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value


def _table(data: dict, name: str, allowed: tuple[str, ...] | None) -> dict:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise ScenarioError(name, "must be a table")
    if allowed is not None:
        for key in table:
            if key not in allowed:
                raise ScenarioError(f"{name}.{key}", "unknown key")
    return table


def parse_scenario(data: dict, name: str = "scenario") -> Scenario:
    """Validate a parsed TOML document; raises :class:`ScenarioError` naming the field."""
    for section in data:
        if section not in SECTIONS:
            raise ScenarioError(section, "unknown section")
    vehicle = make_vehicle(_table(data, "vehicle", None))
    path_spec = _table(data, "path", None)
    if "path" not in data:
        raise ScenarioError("path.type", "required")
    path = make_path(path_spec)

    mpc = _table(data, "mpc", MPC_KEYS)
    horizon = mpc.get("horizon", 10)
    if isinstance(horizon, bool) or not isinstance(horizon, int):
        raise ScenarioError("mpc.horizon", f"must be an integer >= 1, got {horizon!r}")
    if horizon < 1:
        raise ScenarioError("mpc.horizon", f"must be an integer >= 1, got {horizon}")
    dt = _number("mpc.dt", mpc.get("dt", 0.1), positive=True)
    formulation = _choice("mpc.formulation", mpc.get("formulation", "ws"), ("ws", "lo"))
    conventions_name = _choice("mpc.conventions", mpc.get("conventions", "paper"), tuple(CONVENTION_PRESETS))
    conventions = CONVENTION_PRESETS[conventions_name]
    switches = {k: _choice(f"mpc.{k}", mpc[k], v) for k, v in SWITCH_CHOICES.items() if k in mpc}

    weights_name = _choice("mpc.weights", mpc.get("weights", DEFAULT_WEIGHTS[formulation]), tuple(WEIGHT_PRESETS))
    weights = WEIGHT_PRESETS[weights_name]
    explicit = {k: _vector(f"mpc.{k}", mpc[k], 4 if k.startswith("R") else 7, nonneg=True)
                for k in ("Q1", "Q2", "P1", "P2", "R1", "R2") if k in mpc}
    if explicit:
        weights = replace(weights, **explicit)
        weights_name += "+custom"

    bounds = _table(data, "bounds", ("force_max", "vs_min", "vs_max", "sddot_max"))
    force_max = _vector("bounds.force_max", bounds.get("force_max", list(FORCE_MAX)), 3, positive=True)
    vs_min = _number("bounds.vs_min", bounds.get("vs_min", conventions.vs_min))
    vs_max = _number("bounds.vs_max", bounds.get("vs_max", conventions.vs_max))
    if vs_min > vs_max:
        raise ScenarioError("bounds.vs_min", f"lower bound {vs_min:g} exceeds bounds.vs_max = {vs_max:g}")
    conventions = replace(conventions, vs_min=vs_min, vs_max=vs_max, **switches)
    sddot_max = _number("bounds.sddot_max", bounds.get("sddot_max", SDDOT_MAX), positive=True)

    alpha = None
    if "alpha" in mpc:
        alpha = _number("mpc.alpha", mpc["alpha"])
        if not 0.0 <= alpha <= 1.0:
            raise ScenarioError("mpc.alpha", f"must lie in [0, 1], got {alpha:g}")
    if "epsilon" in mpc and "epsilon_rel" in mpc:
        raise ScenarioError("mpc.epsilon", "give epsilon or epsilon_rel, not both")
    epsilon = _number("mpc.epsilon", mpc["epsilon"], nonneg=True) if "epsilon" in mpc else None
    epsilon_rel = _number("mpc.epsilon_rel", mpc["epsilon_rel"], nonneg=True) if "epsilon_rel" in mpc else None

    initial = _table(data, "initial", ("state", "s", "sdot"))
    if "state" not in initial:
        raise ScenarioError("initial.state", "required (6 numbers: x, y, psi, u, v, r)")
    state = _vector("initial.state", initial["state"], 6)
    initial_s = _number("initial.s", initial.get("s", 0.0))
    initial_sdot = _number("initial.sdot", initial.get("sdot", 0.0))
    if "sdot" in initial and conventions.path_dynamics != "second-order":
        raise ScenarioError("initial.sdot", "only for mpc.path_dynamics = \"second-order\"")
    if "sddot_max" in bounds and conventions.path_dynamics != "second-order":
        raise ScenarioError("bounds.sddot_max", "only for mpc.path_dynamics = \"second-order\"")
    if not vs_min <= initial_sdot <= vs_max and conventions.path_dynamics == "second-order":
        raise ScenarioError("initial.sdot", f"{initial_sdot:g} lies outside [bounds.vs_min, bounds.vs_max]")

    sim = _table(data, "sim", ("duration",))
    duration = _number("sim.duration", sim.get("duration", 20.0), positive=True)
    solver_options = dict(_table(data, "solver", None))

    return Scenario(
        vehicle=vehicle, path=path, horizon=horizon, dt=dt, formulation=formulation,
        conventions_name=conventions_name, conventions=conventions,
        weights_name=weights_name, weights=weights, force_max=force_max,
        initial_state=state, initial_s=initial_s, duration=duration,
        initial_sdot=initial_sdot, sddot_max=sddot_max,
        beta=_number("mpc.beta", mpc.get("beta", 1.0), positive=True),
        K=_vector("mpc.K", mpc.get("K", [1.0, 1.0, 1.0]), 3, nonneg=True),
        alpha=alpha, epsilon=epsilon, epsilon_rel=epsilon_rel,
        u_ref=_number("mpc.u_ref", mpc.get("u_ref", 1.0), positive=True),
        solver_options=solver_options, name=name,
    )


def load_scenario(filename: str | FsPath) -> Scenario:
    """Read and validate a scenario file."""
    fs_path = FsPath(filename)
    try:
        text = fs_path.read_text()
    except FileNotFoundError:
        raise ScenarioError("scenario", f"file not found: {filename}") from None
    except OSError as exc:
        raise ScenarioError("scenario", f"cannot read {filename}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("scenario", f"invalid TOML in {filename}: {exc}") from None
    return parse_scenario(data, name=fs_path.stem)
