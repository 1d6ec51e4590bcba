"""Scenario files (TOML): parsing and validation into one frozen :class:`Scenario`.

Every key is optional unless marked; unknown sections or keys are errors. The
format is documented for users in ``docs/formats.md``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path as FsPath
from typing import Any

from problems.errors import ScenarioError
from problems.paths import Path, make_path
from problems.presets import (
    ALPHA_RULES,
    CONVENTION_PRESETS,
    COORDINATES,
    EPSILON_RULES,
    Q_EPS,
    TERMINAL_SETS,
    DEFAULT_WEIGHTS,
    FORCE_MAX,
    SDDOT_MAX,
    SWITCH_CHOICES,
    WEIGHT_PRESETS,
    Conventions,
    Weights,
)
from problems.validate import choice, integer, number, vector
from problems.vehicle import Vehicle, make_vehicle

# Default ε of the LO relaxation (20), relative to J1*: δ = J1* (1 + epsilon_rel).
DEFAULT_EPSILON_REL = 0.01

# N = 200 solves cold in ~4 s and ~210 MB with IPOPT on a 2-core machine; N = 400 took 17 s and ended at
# IPOPT's iteration limit (measured on paper-ws): horizons beyond 200 are refused.
MAX_HORIZON = 200
# The Falcon's speeds under full thrust (500 N, 500 N·m) are 1.4 m/s surge, 1.0 m/s sway, 2.5 rad/s yaw:
# initial velocities beyond a few times these are outside the model's physical range.
MAX_INITIAL_SPEED = 5.0  # |u|, |v| [m/s]
MAX_INITIAL_YAW_RATE = 5.0  # |r| [rad/s]
MAX_STEPS = 1_000_000  # closed-loop steps, round(duration / dt)
SECTIONS = ("vehicle", "path", "mpc", "bounds", "initial", "sim", "solver", "plant")
PLANT_KEYS = ("current", "current_direction", "mismatch", "noise", "noise_seed")
# A current beyond the Falcon's top speed under full thrust (1.4 m/s surge) makes path following impossible;
# MAX_CURRENT leaves room for studies of that regime.
MAX_CURRENT = 5.0  # [m/s]
MISMATCH_RANGE = (-0.9, 10.0)  # plant coefficients between 0.1× and 11× the model's
MAX_NOISE_SEED = 2**63 - 1
# Section V keys (docs/section5.md); all but the first only with coordinates = "error".
SECTION5_KEYS = ("coordinates", "terminal", "terminal_box", "alpha_rule", "epsilon_rule", "q_eps", "Q_eps",
                 "epsilon_max", "epsilon_offset")
MPC_KEYS = (
    "horizon", "dt", "formulation", "conventions", *SWITCH_CHOICES, "weights",
    "Q1", "Q2", "P1", "P2", "R1", "R2", "beta", "K", "alpha", "epsilon", "epsilon_rel", "u_ref",
    *SECTION5_KEYS,
)


@dataclass(frozen=True)
class PlantSettings:
    """Where the simulated plant differs from the controller's model (the ``[plant]`` section); the default is none."""

    current: float = 0.0  # speed of a constant ocean current [m/s]
    current_direction: float = 0.0  # where it flows toward [deg], counter-clockwise from +x
    mismatch: float = 0.0  # every plant coefficient of (2) is the model's × (1 + mismatch)
    noise: tuple[float, ...] | None = None  # σ of the measured (x, y, ψ, u, v, r); s (and ṡ) are not measured
    noise_seed: int = 0

    @property
    def nominal(self) -> bool:
        """Whether the plant is the controller's model, measured exactly."""
        return not self.as_table()

    def current_vector(self) -> tuple[float, float]:
        """The current's inertial-frame velocity (ẋ, ẏ) [m/s]."""
        a = math.radians(self.current_direction)
        return (self.current * math.cos(a), self.current * math.sin(a)) if self.current else (0.0, 0.0)

    def vehicle(self, model: Vehicle) -> Vehicle:
        """The plant's coefficients: the model's times 1 + mismatch."""
        if not self.mismatch:
            return model
        f = 1.0 + self.mismatch
        return replace(model, **{k.name: getattr(model, k.name) * f for k in fields(model)})

    def as_table(self) -> dict[str, Any]:
        """The ``[plant]`` table that parses back to these settings (only the keys in effect)."""
        out: dict[str, Any] = {}
        if self.current:
            out.update(current=self.current, current_direction=self.current_direction)
        if self.mismatch:
            out["mismatch"] = self.mismatch
        if self.noise is not None and any(self.noise):
            out.update(noise=list(self.noise), noise_seed=self.noise_seed)
        return out


def parse_plant(table: dict) -> PlantSettings:
    """The ``[plant]`` table: ranges checked, each error naming ``plant.<key>``."""
    for key in table:
        if key not in PLANT_KEYS:
            raise ScenarioError(f"plant.{key}", f"unknown key (keys: {', '.join(PLANT_KEYS)})")
    current = number("plant.current", table.get("current", 0.0), nonneg=True)
    if current > MAX_CURRENT:
        raise ScenarioError("plant.current", f"must be <= {MAX_CURRENT:g} m/s, got {current:g}")
    if "current_direction" in table and "current" not in table:
        raise ScenarioError("plant.current_direction", "only with plant.current")
    direction = number("plant.current_direction", table.get("current_direction", 0.0))
    if not -360.0 <= direction <= 360.0:
        raise ScenarioError("plant.current_direction", f"must lie in [-360, 360] degrees, got {direction:g}")
    mismatch = number("plant.mismatch", table.get("mismatch", 0.0))
    lo, hi = MISMATCH_RANGE
    if not lo <= mismatch <= hi:
        raise ScenarioError("plant.mismatch", f"must lie in [{lo:g}, {hi:g}], got {mismatch:g}")
    noise = None
    if "noise" in table:
        if not isinstance(table["noise"], (list, tuple)) or len(table["noise"]) != 6:
            raise ScenarioError("plant.noise", "must be 6 numbers: σ of x, y, ψ, u, v, r")
        noise = vector("plant.noise", table["noise"], 6, nonneg=True)
    elif "noise_seed" in table:
        raise ScenarioError("plant.noise_seed", "only with plant.noise")
    seed = integer("plant.noise_seed", table.get("noise_seed", 0), 0, MAX_NOISE_SEED)
    return PlantSettings(current, direction, mismatch, noise, seed)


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
    max_path_error: float | None = None  # a closed loop ends as diverged beyond it (default: 10 × initial distance + 5 m)
    sddot_max: float = SDDOT_MAX  # |s̈| bound under (39)
    beta: float = 1.0
    K: tuple[float, float, float] = (1.0, 1.0, 1.0)
    alpha: float | None = None  # a fixed WS weight replacing the logistic rule (15)
    epsilon: float | None = None  # absolute ε of (20)
    epsilon_rel: float | None = None  # ε relative to J1*
    u_ref: float = 1.0
    solver_options: dict[str, Any] = field(default_factory=dict)
    name: str = "scenario"
    # Section V (docs/section5.md); the defaults are the plain problem (11).
    coordinates: str = "plant"  # "plant" | "error": the error coordinates (33)-(34), (25)
    terminal: str = "none"  # Π̃ of (27)/(30): "origin" {0}, "rest" {0, ṡ = 0}, "box", or "none"
    terminal_box: tuple[float, ...] | None = None  # half-widths on (x̃, ỹ, ψ̃, ũ, ṽ, r̃) for "box"
    alpha_rule: str = "logistic"  # WS: (15), or the α-subproblem (28)
    epsilon_rule: str = "fixed"  # LO: ε of (20), or Theorem 3's rule
    q_eps: float = Q_EPS  # Q_ε = q_eps · Q1 (Theorem 3)
    Q_eps: tuple[float, ...] | None = None  # an absolute diag(Q_ε) on (x̃, ỹ, ψ̃, ũ, ṽ, r̃), replacing q_eps · Q1
    epsilon_max: float | None = None  # Theorem 3's ε clamped from above at this (the authors' code: 15)
    epsilon_offset: float = 0.0  # a constant added to Theorem 3's ε after the clamp (the authors' code: 5)
    plant: PlantSettings = field(default_factory=PlantSettings)  # the simulated plant's differences from the model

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
    horizon = integer("mpc.horizon", mpc.get("horizon", 10), 1, MAX_HORIZON)
    dt = number("mpc.dt", mpc.get("dt", 0.1), positive=True)
    formulation = choice("mpc.formulation", mpc.get("formulation", "ws"), ("ws", "lo"))
    conventions_name = choice("mpc.conventions", mpc.get("conventions", "paper"), tuple(CONVENTION_PRESETS))
    conventions = CONVENTION_PRESETS[conventions_name]
    switches = {k: choice(f"mpc.{k}", mpc[k], v) for k, v in SWITCH_CHOICES.items() if k in mpc}
    section5 = _section5(mpc, formulation)
    if section5.get("coordinates") == "error":
        # The error control (35) needs s̈, hence the path dynamics (39).
        if switches.get("path_dynamics", "second-order") != "second-order":
            raise ScenarioError("mpc.path_dynamics", 'must be "second-order" with mpc.coordinates = "error"')
        switches["path_dynamics"] = "second-order"

    weights_name = choice("mpc.weights", mpc.get("weights", DEFAULT_WEIGHTS[formulation]), tuple(WEIGHT_PRESETS))
    weights = WEIGHT_PRESETS[weights_name]
    explicit = {k: vector(f"mpc.{k}", mpc[k], 4 if k.startswith("R") else 7, nonneg=True)
                for k in ("Q1", "Q2", "P1", "P2", "R1", "R2") if k in mpc}
    if explicit:
        weights = replace(weights, **explicit)
        weights_name += "+custom"

    bounds = _table(data, "bounds", ("force_max", "vs_min", "vs_max", "sddot_max"))
    force_max = vector("bounds.force_max", bounds.get("force_max", list(FORCE_MAX)), 3, positive=True)
    vs_min = number("bounds.vs_min", bounds.get("vs_min", conventions.vs_min))
    vs_max = number("bounds.vs_max", bounds.get("vs_max", conventions.vs_max))
    if vs_min > vs_max:
        raise ScenarioError("bounds.vs_min", f"lower bound {vs_min:g} exceeds bounds.vs_max = {vs_max:g}")
    conventions = replace(conventions, vs_min=vs_min, vs_max=vs_max, **switches)
    sddot_max = number("bounds.sddot_max", bounds.get("sddot_max", SDDOT_MAX), positive=True)

    for key, only in (("alpha", "ws"), ("beta", "ws"), ("K", "ws"), ("epsilon", "lo"), ("epsilon_rel", "lo")):
        if key in mpc and formulation != only:
            raise ScenarioError(f"mpc.{key}", f"only for mpc.formulation = {only!r}")
    alpha = None
    if "alpha" in mpc:
        alpha = number("mpc.alpha", mpc["alpha"])
        if not 0.0 <= alpha <= 1.0:
            raise ScenarioError("mpc.alpha", f"must lie in [0, 1], got {alpha:g}")
    if "epsilon" in mpc and "epsilon_rel" in mpc:
        raise ScenarioError("mpc.epsilon", "give epsilon or epsilon_rel, not both")
    epsilon = number("mpc.epsilon", mpc["epsilon"], nonneg=True) if "epsilon" in mpc else None
    epsilon_rel = number("mpc.epsilon_rel", mpc["epsilon_rel"], nonneg=True) if "epsilon_rel" in mpc else None

    initial = _table(data, "initial", ("state", "s", "sdot"))
    if "state" not in initial:
        raise ScenarioError("initial.state", "required (6 numbers: x, y, psi, u, v, r)")
    state = vector("initial.state", initial["state"], 6)
    for entry, value, limit, unit in (("u", state[3], MAX_INITIAL_SPEED, "m/s"), ("v", state[4], MAX_INITIAL_SPEED, "m/s"),
                                      ("r", state[5], MAX_INITIAL_YAW_RATE, "rad/s")):
        if abs(value) > limit:
            raise ScenarioError("initial.state", f"{entry} = {value:g} {unit} is outside the model's range "
                                                 f"(|{entry}| <= {limit:g} {unit})")
    initial_s = number("initial.s", initial.get("s", 0.0))
    initial_sdot = number("initial.sdot", initial.get("sdot", 0.0))
    if "sdot" in initial and conventions.path_dynamics != "second-order":
        raise ScenarioError("initial.sdot", "only for mpc.path_dynamics = \"second-order\"")
    if "sddot_max" in bounds and conventions.path_dynamics != "second-order":
        raise ScenarioError("bounds.sddot_max", "only for mpc.path_dynamics = \"second-order\"")
    if not vs_min <= initial_sdot <= vs_max and conventions.path_dynamics == "second-order":
        raise ScenarioError("initial.sdot", f"{initial_sdot:g} lies outside [bounds.vs_min, bounds.vs_max]")

    sim = _table(data, "sim", ("duration", "max_path_error"))
    duration = number("sim.duration", sim.get("duration", 20.0), positive=True)
    max_path_error = number("sim.max_path_error", sim["max_path_error"], positive=True) if "max_path_error" in sim else None
    if not duration / dt <= MAX_STEPS:
        raise ScenarioError("sim.duration", f"gives {duration / dt:.3g} steps of mpc.dt; at most {MAX_STEPS}")
    solver_options = dict(_table(data, "solver", None))
    plant = parse_plant(_table(data, "plant", None))

    return Scenario(
        vehicle=vehicle, path=path, horizon=horizon, dt=dt, formulation=formulation,
        conventions_name=conventions_name, conventions=conventions,
        weights_name=weights_name, weights=weights, force_max=force_max,
        initial_state=state, initial_s=initial_s, duration=duration, max_path_error=max_path_error,
        initial_sdot=initial_sdot, sddot_max=sddot_max,
        beta=number("mpc.beta", mpc.get("beta", 1.0), positive=True),
        K=vector("mpc.K", mpc.get("K", [1.0, 1.0, 1.0]), 3, nonneg=True),
        alpha=alpha, epsilon=epsilon, epsilon_rel=epsilon_rel,
        u_ref=number("mpc.u_ref", mpc.get("u_ref", 1.0), positive=True),
        solver_options=solver_options, name=name, plant=plant, **section5,
    )


def _section5(mpc: dict, formulation: str) -> dict[str, Any]:
    """The Section V keys (docs/section5.md): only with coordinates = "error", defaults per formulation."""
    coordinates = choice("mpc.coordinates", mpc.get("coordinates", "plant"), COORDINATES)
    if coordinates != "error":
        for key in SECTION5_KEYS[1:]:
            if key in mpc:
                raise ScenarioError(f"mpc.{key}", 'only for mpc.coordinates = "error"')
        return {}
    for key, only in (("alpha_rule", "ws"), ("epsilon_rule", "lo"), ("q_eps", "lo"), ("Q_eps", "lo"),
                      ("epsilon_max", "lo"), ("epsilon_offset", "lo")):
        if key in mpc and formulation != only:
            raise ScenarioError(f"mpc.{key}", f"only for mpc.formulation = {only!r}")
    terminal = choice("mpc.terminal", mpc.get("terminal", "origin"), TERMINAL_SETS)
    box = None
    if terminal == "box":
        if "terminal_box" not in mpc:
            raise ScenarioError("mpc.terminal_box", 'required with mpc.terminal = "box" (6 numbers)')
        box = vector("mpc.terminal_box", mpc["terminal_box"], 6, nonneg=True)
    elif "terminal_box" in mpc:
        raise ScenarioError("mpc.terminal_box", 'only for mpc.terminal = "box"')
    out: dict[str, Any] = {"coordinates": coordinates, "terminal": terminal, "terminal_box": box}
    if formulation == "ws":
        out["alpha_rule"] = choice("mpc.alpha_rule", mpc.get("alpha_rule", "subproblem"), ALPHA_RULES)
    else:
        out["epsilon_rule"] = choice("mpc.epsilon_rule", mpc.get("epsilon_rule", "theorem3"), EPSILON_RULES)
        q_eps = number("mpc.q_eps", mpc.get("q_eps", Q_EPS))
        if not 0.0 < q_eps < 1.0:
            raise ScenarioError("mpc.q_eps", f"must lie in (0, 1) (Q1 > Q_eps > 0), got {q_eps:g}")
        out["q_eps"] = q_eps
        if "Q_eps" in mpc:
            if "q_eps" in mpc:
                raise ScenarioError("mpc.Q_eps", "give q_eps (relative to Q1) or Q_eps (absolute), not both")
            # Absolute, as in the authors' code (0.1·I): Theorem 3's Q1 > Q_ε may then fail, which is allowed.
            out["Q_eps"] = vector("mpc.Q_eps", mpc["Q_eps"], 6, nonneg=True)
        if "epsilon_max" in mpc:
            out["epsilon_max"] = number("mpc.epsilon_max", mpc["epsilon_max"], nonneg=True)
        if "epsilon_offset" in mpc:
            out["epsilon_offset"] = number("mpc.epsilon_offset", mpc["epsilon_offset"], nonneg=True)
        if out["epsilon_rule"] != "theorem3":
            for key in ("Q_eps", "epsilon_max", "epsilon_offset"):
                if key in mpc:
                    raise ScenarioError(f"mpc.{key}", 'only for mpc.epsilon_rule = "theorem3"')
    return out


def builtin_names() -> list[str]:
    """The scenarios that ship with the package (problems/scenarios/*.toml), by name."""
    folder = resources.files("problems") / "scenarios"
    return sorted(f.name.removesuffix(".toml") for f in folder.iterdir() if f.name.endswith(".toml"))


def _parse_text(text: str, source: str, name: str) -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("scenario", f"invalid TOML in {source}: {exc}") from None
    except RecursionError:
        raise ScenarioError("scenario", f"invalid TOML in {source}: nested too deeply") from None
    return parse_scenario(data, name=name)


def load_builtin(name: str) -> Scenario:
    """A built-in scenario by name (``paper-ws``, …)."""
    if name not in builtin_names():
        raise ScenarioError("scenario", f"no built-in scenario {name!r} (built-in: {', '.join(builtin_names())})")
    text = (resources.files("problems") / "scenarios" / f"{name}.toml").read_text(encoding="utf-8")
    return _parse_text(text, f"built-in scenario {name}", name)


def load_scenario(filename: str | FsPath) -> Scenario:
    """Read and validate a scenario file, or a built-in scenario given by name (``paper-ws``)."""
    fs_path = FsPath(filename)
    if not fs_path.exists() and str(filename) in builtin_names():
        return load_builtin(str(filename))
    try:
        text = fs_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError("scenario", f"file not found: {filename} (nor a built-in scenario: "
                                        f"{', '.join(builtin_names())})") from None
    except UnicodeDecodeError:
        raise ScenarioError("scenario", f"{filename} is not UTF-8 text") from None
    except OSError as exc:
        raise ScenarioError("scenario", f"cannot read {filename}: {exc.strerror}") from None
    return _parse_text(text, str(filename), fs_path.stem)
