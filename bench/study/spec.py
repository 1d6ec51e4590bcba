"""Study specifications: a base scenario, families of grid axes and seeded draws, solvers; expanded to runs.

A spec is a TOML file (or the same dict in code, :mod:`bench.study.testsets`)::

    [study]
    name = "my-study"            # default: the file's stem
    base = "paper-ws"            # built-in scenario name or scenario file (relative to the spec)
    solvers = ["ipopt", "sqp-piqp-rti"]   # configuration labels (default: the fast set, FAST)
    steps = 100                  # closed-loop steps per run (default: each scenario's [sim] duration)
    time_limit_s = 600           # wall time per run (building and compiling included)
    repeats = 1                  # timed repetitions of every run, interleaved across solvers
    seed = 0                     # of the random draws (and the default noise seed)

    [options.sqp-piqp]           # backend options per label, validated by the backend's options dataclass
    max_iter = 50

    [set]                        # fixed overrides of the base, dotted keys
    "mpc.horizon" = 20

    [grid]                       # axes, crossed
    "path.type" = ["sinusoid", "line"]
    "mpc.horizon" = [10, 20]

    [random]                     # seeded draws at every grid point
    draws = 4
    "start.offset" = {uniform = [0.0, 2.0]}
    "mpc.beta" = {loguniform = [0.1, 10.0]}

    [[family]]                   # instead of [grid]/[random]: families, each with its own set/grid/random
    name = "horizon"
    grid = {"mpc.horizon" = [10, 20, 40]}

Keys are scenario keys (``section.key``, ``section.key[i]`` for one entry of a list,
``section`` alone for a whole table; docs/formats.md) plus two study-only sections:

* ``start.offset`` (m, + to the left of the path direction), ``start.heading_error``
  (rad), ``start.velocity`` ([u, v, r]), ``start.s``: the initial state computed from
  the path at s (written into ``initial.state`` of the generated scenario);
* ``plant.current`` (m/s) and ``plant.current_direction`` (degrees, the direction the
  current flows toward, counter-clockwise from +x), ``plant.mismatch`` (every plant
  coefficient times 1 + mismatch against the model's), ``plant.noise`` (σ of the
  measured (x, y, ψ, u, v, r), 6 numbers) and ``plant.noise_seed`` (default: the
  study's seed): the plant only, the scenario's ``[plant]`` section (the base's, if it
  has one, overridden key by key). The generated scenario file carries it, so
  ``mompc simulate`` of that file reproduces the run.

Changing ``path.type`` resets the path table to that type's defaults (PATH_DEFAULTS).
Every bad value raises ScenarioError naming ``<section>.<key>`` of the spec.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
import tomllib
import zlib
from dataclasses import dataclass, field
from importlib import resources
from itertools import product
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from problems.errors import ScenarioError

STUDY_KEYS = ("name", "base", "solvers", "steps", "time_limit_s", "repeats", "seed")
SPEC_SECTIONS = ("study", "options", "set", "grid", "random", "family", "base_scenario")
FAMILY_KEYS = ("name", "set", "grid", "random", "solvers")
START_KEYS = ("offset", "heading_error", "velocity", "s")
# The fast configurations: the default solvers of a study (those available here).
FAST = ("ipopt", "sqp-piqp-rti", "sqp-clarabel-rti", "pmp-cgmres")
DEFAULT_TIME_LIMIT_S = 600.0
MAX_RUNS = 1_000_000
# The path table a change of ``path.type`` starts from (the built-in scenarios' paths).
PATH_DEFAULTS: dict[str, dict[str, Any]] = {
    "sinusoid": {"type": "sinusoid"},
    "line": {"type": "line", "origin": [0.0, 0.0], "heading": 0.0},
    "circle": {"type": "circle", "radius": 3.0},
    "figure8": {"type": "figure8", "size": 4.0},
    "waypoints": {"type": "waypoints",
                  "points": [[0.0, 0.0], [3.0, 1.0], [6.0, -1.0], [9.0, 1.5], [12.0, 0.0]]},
}
# Scenario keys that change neither the OCP nor the problem's maps: problems differing only in these
# share one built problem in a worker (bench/study/worker.py).
NON_STRUCTURAL = {"initial": None, "sim": None, "solver": None, "plant": None,
                  "mpc": ("beta", "alpha", "epsilon", "epsilon_rel")}
_KEY = re.compile(r"^([a-z_]+)(?:\.([A-Za-z_0-9]+))?(?:\[(\d+)\])?$")
_DISTRIBUTIONS = ("uniform", "loguniform", "normal", "choice", "integers")


def canonical(value: Any) -> str:
    """The canonical JSON text of a value (sorted keys): what run keys hash."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def digest(value: Any, n: int = 16) -> str:
    return hashlib.sha256(canonical(value).encode()).hexdigest()[:n]


@dataclass(frozen=True)
class ScenarioPoint:
    """One generated scenario: its family, the scenario tables (TOML-ready), the plant's settings."""

    family: str
    index: int  # within the family
    scenario: dict  # the resolved scenario tables (every section but [solver] and [plant])
    plant: dict  # the [plant] table (only the keys in effect); {} for the nominal plant
    values: dict  # the axis values that made it (spec keys -> value), for the report

    @property
    def scenario_id(self) -> str:
        return digest({"scenario": self.scenario, "plant": self.plant}, 12)

    def tables(self) -> dict:
        """The whole scenario, its [plant] table included: what the run parses and its file holds."""
        return {**self.scenario, "plant": dict(self.plant)} if self.plant else dict(self.scenario)

    def structure_key(self) -> str:
        """The scenario without the keys that leave the built problem unchanged (NON_STRUCTURAL)."""
        return structure_key(self.scenario)


def structure_key(scenario: dict) -> str:
    kept = {}
    for section, table in scenario.items():
        drop = NON_STRUCTURAL.get(section, ())
        if drop is None:
            continue
        kept[section] = {k: v for k, v in table.items() if k not in drop} if isinstance(table, dict) else table
    return digest(kept, 24)


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of the study."""

    run_key: str
    point: ScenarioPoint
    label: str  # configuration label (an accepted --solver name)
    options: dict  # the options given on top of the configuration's (validated); the record resolves all
    resolved_options: dict  # every option of the backend, resolved
    steps: int
    time_limit_s: float
    repeat: int
    role: str = "study"  # "study", or "reference" (the reference closed loop of a comparison)

    @property
    def family(self) -> str:
        return self.point.family

    def task(self) -> dict:
        """What a worker needs (plain data, picklable)."""
        return {"run_key": self.run_key, "scenario": self.point.tables(),
                "name": f"{self.point.family}-{self.point.scenario_id}", "label": self.label,
                "options": self.options, "steps": self.steps, "time_limit_s": self.time_limit_s,
                "structure": self.point.structure_key(), "role": self.role}


@dataclass
class StudySpec:
    """A parsed study specification."""

    name: str
    base: dict
    base_name: str
    solvers: list[str]
    steps: int | None
    time_limit_s: float
    repeats: int
    seed: int
    options: dict[str, dict]
    families: list[dict]  # {"name", "set", "grid", "random", "solvers"}
    source: dict = field(default_factory=dict)  # the spec as given (for study.json)

    def points(self) -> list[ScenarioPoint]:
        out = []
        for fam in self.families:
            out += _expand_family(self, fam)
        return out

    def runs(self, points: list[ScenarioPoint] | None = None) -> list[RunSpec]:
        """Every run, repeat-major then scenario then solver (timed repetitions interleaved across solvers)."""
        points = self.points() if points is None else points
        fam_solvers = {f["name"]: f.get("solvers") or self.solvers for f in self.families}
        for label in {s for v in fam_solvers.values() for s in v}:
            resolve_options(label, self.options.get(label, {}), f"options.{label}")
        runs = []
        for r in range(self.repeats):
            for pt in points:
                for label in fam_solvers[pt.family]:
                    steps = self.steps if self.steps is not None else _steps_of(pt.scenario)
                    runs.append(make_run(pt, label, self.options.get(label, {}), steps, self.time_limit_s, r))
        if len(runs) > MAX_RUNS:
            raise ScenarioError("grid", f"gives {len(runs)} runs; at most {MAX_RUNS}")
        return runs

    def check_distinct(self, points: list[ScenarioPoint]) -> None:
        """Two equal scenarios in one family (a grid value given twice) would be one run: an error."""
        seen: dict[tuple[str, str], ScenarioPoint] = {}
        for p in points:
            first = seen.setdefault((p.family, p.scenario_id), p)
            if first is not p:
                raise ScenarioError("grid", f"family {p.family!r}: scenarios {first.index} and {p.index} are the "
                                            f"same scenario ({canonical(p.values)}); give each value once")


def resolve_options(label: str, given: dict, where: str = "options", reference: bool = False) -> dict:
    """Every option of the configuration's backend: its own (the reference's), then ``given`` (validated)."""
    from solvers import configuration
    from solvers import reference as reference_configuration

    config = reference_configuration() if reference else configuration(label)
    try:
        return config.backend.options.from_table({**config.options, **given}, config.solver).as_dict()
    except ScenarioError as exc:
        raise ScenarioError(f"{where}.{exc.field.removeprefix('solver.')}", exc.message) from None


def make_run(point: ScenarioPoint, label: str, options: dict, steps: int, time_limit_s: float, repeat: int,
             role: str = "study") -> RunSpec:
    """One run; its key hashes the family, resolved scenario, plant, configuration label, resolved options, steps
    and repeat (a scenario in two families is two runs: each family's tables are complete).

    ``role = "reference"``: the reference configuration (solvers.reference(), label ``label``), the
    yardstick of a comparison's same-answer check.
    """
    resolved = resolve_options(label, options, reference=role == "reference")
    key = digest({"family": point.family, "scenario": point.scenario, "plant": point.plant, "solver": label,
                  "options": resolved, "steps": steps, "repeat": repeat}, 20)
    return RunSpec(key, point, label, dict(options), resolved, steps, time_limit_s, repeat, role)


def _steps_of(scenario: dict) -> int:
    dt = float(scenario.get("mpc", {}).get("dt", 0.1))
    return max(1, round(float(scenario.get("sim", {}).get("duration", 20.0)) / dt))


# -- reading ----------------------------------------------------------------------------------
def base_table(name: str, relative_to: Path | None = None) -> dict:
    """The raw TOML tables of a built-in scenario or a scenario file."""
    from problems.scenario import builtin_names

    path = Path(name) if relative_to is None or Path(name).is_absolute() else relative_to / name
    if path.is_file():
        text = path.read_text(encoding="utf-8")
    elif name in builtin_names():
        text = (resources.files("problems") / "scenarios" / f"{name}.toml").read_text(encoding="utf-8")
    else:
        raise ScenarioError("study.base", f"no scenario file {name!r} and no built-in scenario of that name "
                                          f"(built-in: {', '.join(builtin_names())})")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("study.base", f"invalid TOML in {name}: {exc}") from None


def load_spec(filename: str | Path) -> StudySpec:
    """Read and check a study spec file."""
    path = Path(filename)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError("spec", f"file not found: {filename}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError("spec", f"cannot read {filename}: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("spec", f"invalid TOML in {filename}: {exc}") from None
    return parse_spec(data, default_name=path.stem, relative_to=path.parent)


def _integer(key: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ScenarioError(key, f"must be an integer in [{lo}, {hi}], got {value!r}")
    return value


def _table(key: str, value: Any) -> dict:
    if not isinstance(value, dict):
        raise ScenarioError(key, "must be a table")
    return value


def parse_spec(data: dict, default_name: str = "study", relative_to: Path | None = None,
               solvers: list[str] | None = None) -> StudySpec:
    """Check a spec (a parsed TOML document); ``solvers`` replaces ``study.solvers`` when given."""
    from solvers import available_labels, labels

    for section in data:
        if section not in SPEC_SECTIONS:
            raise ScenarioError(section, f"unknown section (sections: {', '.join(SPEC_SECTIONS[:-1])})")
    study = _table("study", data.get("study", {}))
    for key in study:
        if key not in STUDY_KEYS:
            raise ScenarioError(f"study.{key}", f"unknown key (keys: {', '.join(STUDY_KEYS)})")
    name = study.get("name", default_name)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]{1,80}", name):
        raise ScenarioError("study.name", f"must be 1-80 letters, digits, '_', '.', '-', got {name!r}")
    if "base_scenario" in data:  # a base given inline (the test sets)
        base, base_name = copy.deepcopy(_table("base_scenario", data["base_scenario"])), "inline"
        if "base" in study:
            raise ScenarioError("study.base", "give study.base or [base_scenario], not both")
    else:
        base_name = study.get("base", "paper-ws")
        if not isinstance(base_name, str):
            raise ScenarioError("study.base", "must be a scenario name or file")
        base = base_table(base_name, relative_to)
    base.pop("solver", None)  # options are per solver: [options.<label>]

    known, here = labels(), available_labels()

    def solver_list(key: str, value: Any) -> list[str]:
        if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
            raise ScenarioError(key, "must be a non-empty list of configuration labels")
        unknown = [v for v in value if v not in known]
        if unknown:
            raise ScenarioError(key, f"unknown solver(s) {', '.join(unknown)} (known: {', '.join(known)})")
        missing = [v for v in value if v not in here]
        if missing:
            raise ScenarioError(key, f"not available here: {', '.join(missing)}")
        return list(dict.fromkeys(value))

    if solvers is not None:
        chosen = solver_list("--solvers", solvers)
    elif "solvers" in study:
        chosen = solver_list("study.solvers", study["solvers"])
    else:
        chosen = [s for s in FAST if s in here] or here[:1]
    steps = None if "steps" not in study else _integer("study.steps", study["steps"], 1, 1_000_000)
    limit = study.get("time_limit_s", DEFAULT_TIME_LIMIT_S)
    if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not 0 < limit <= 1e7 or not math.isfinite(limit):
        raise ScenarioError("study.time_limit_s", f"must be a number of seconds in (0, 1e7], got {limit!r}")
    repeats = _integer("study.repeats", study.get("repeats", 1), 1, 100)
    seed = _integer("study.seed", study.get("seed", 0), 0, 2**63 - 1)
    options = _table("options", data.get("options", {}))
    for label, table in options.items():
        if label not in known:
            raise ScenarioError(f"options.{label}", f"unknown solver (known: {', '.join(known)})")
        _table(f"options.{label}", table)
        resolve_options(label, table, f"options.{label}")

    top = {k: data[k] for k in ("set", "grid", "random") if k in data}
    if "family" in data:
        fams = data["family"]
        if not isinstance(fams, list) or not fams:
            raise ScenarioError("family", "must be an array of tables ([[family]])")
        if "grid" in top or "random" in top:
            raise ScenarioError("grid", "give [grid]/[random] or [[family]] tables, not both")
        families = []
        for i, fam in enumerate(fams):
            _table(f"family[{i}]", fam)
            for key in fam:
                if key not in FAMILY_KEYS:
                    raise ScenarioError(f"family[{i}].{key}", f"unknown key (keys: {', '.join(FAMILY_KEYS)})")
            fname = fam.get("name")
            if not isinstance(fname, str) or not re.fullmatch(r"[A-Za-z0-9_.-]{1,60}", fname):
                raise ScenarioError(f"family[{i}].name", f"required: 1-60 letters, digits, '_', '.', '-', got {fname!r}")
            if fname in {f["name"] for f in families}:
                raise ScenarioError(f"family[{i}].name", f"{fname!r} appears twice")
            entry = {"name": fname, "set": {**top.get("set", {}), **fam.get("set", {})},
                     "grid": fam.get("grid", {}), "random": fam.get("random", {}),
                     "origin": {k: f"family[{i}].set" for k in fam.get("set", {})}}
            if "solvers" in fam and solvers is None:
                entry["solvers"] = solver_list(f"family[{i}].solvers", fam["solvers"])
            families.append(entry)
    else:
        families = [{"name": name, "set": top.get("set", {}), "grid": top.get("grid", {}),
                     "random": top.get("random", {}), "origin": {}}]
    spec = StudySpec(name, base, base_name, chosen, steps, float(limit), repeats, seed,
                     {k: dict(v) for k, v in options.items()}, families, source=copy.deepcopy(data))
    for fam in families:  # check every table's form now; every value when expanded
        _check_family(fam)
    spec.check_distinct(spec.points())  # every generated scenario is validated here (bad values name their key)
    return spec


def _check_family(fam: dict) -> None:
    where = fam["name"]
    for section in ("set", "grid", "random"):
        _table(f"{section}", fam[section])
    for key in fam["set"]:
        _parse_key(f"set.{key}", key)
    for key, values in fam["grid"].items():
        _parse_key(f"grid.{key}", key)
        if not isinstance(values, list) or not values:
            raise ScenarioError(f"grid.{key}", f"must be a non-empty list of values (family {where!r})")
    rnd = fam["random"]
    if rnd:
        _integer("random.draws", rnd.get("draws"), 1, 100_000)
        for key, dist in rnd.items():
            if key == "draws":
                continue
            _parse_key(f"random.{key}", key)
            _distribution(f"random.{key}", dist)


def _parse_key(where: str, key: str) -> tuple[str, str | None, int | None]:
    from problems.scenario import PLANT_KEYS, SECTIONS

    m = _KEY.match(key) if isinstance(key, str) else None
    if m is None:
        raise ScenarioError(where, "not a key of the form section.key or section.key[i]")
    section, name, index = m.group(1), m.group(2), m.group(3)
    if section == "solver":
        raise ScenarioError(where, "solver options go in [options.<label>]")
    if section == "plant":
        if name not in PLANT_KEYS or index is not None:
            raise ScenarioError(where, f"plant keys: {', '.join(PLANT_KEYS)}")
    elif section == "start":
        if name not in START_KEYS or index is not None:
            raise ScenarioError(where, f"start keys: {', '.join(START_KEYS)}")
    elif section not in SECTIONS:
        raise ScenarioError(where, f"unknown section {section!r} (scenario sections, start, plant)")
    return section, name, None if index is None else int(index)


def _distribution(where: str, dist: Any) -> tuple[str, Any]:
    if not isinstance(dist, dict) or len(dist) != 1 or next(iter(dist)) not in _DISTRIBUTIONS:
        raise ScenarioError(where, f"must be one of {{{' | '.join(f'{d} = …' for d in _DISTRIBUTIONS)}}}")
    kind, args = next(iter(dist.items()))
    if kind == "choice":
        if not isinstance(args, list) or not args:
            raise ScenarioError(where, "choice needs a non-empty list")
        return kind, args
    if (not isinstance(args, list) or len(args) != 2
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in args)):
        raise ScenarioError(where, f"{kind} needs [low, high] (normal: [mean, sd]), two finite numbers")
    lo, hi = args
    if kind in ("uniform", "integers") and not lo <= hi:
        raise ScenarioError(where, f"low {lo} exceeds high {hi}")
    if kind == "loguniform" and not 0 < lo <= hi:
        raise ScenarioError(where, "loguniform needs 0 < low <= high")
    if kind == "normal" and hi < 0:
        raise ScenarioError(where, "the standard deviation must be >= 0")
    return kind, args


def _draw(rng: np.random.Generator, kind: str, args: Any) -> Any:
    if kind == "uniform":
        return float(rng.uniform(args[0], args[1]))
    if kind == "loguniform":
        return float(math.exp(rng.uniform(math.log(args[0]), math.log(args[1]))))
    if kind == "normal":
        return float(rng.normal(args[0], args[1]))
    if kind == "integers":
        return int(rng.integers(int(args[0]), int(args[1]) + 1))
    return copy.deepcopy(args[int(rng.integers(len(args)))])


# -- expansion --------------------------------------------------------------------------------
def _expand_family(spec: StudySpec, fam: dict) -> list[ScenarioPoint]:
    grid = fam["grid"]
    axes = list(grid)
    rnd = {k: v for k, v in fam["random"].items() if k != "draws"}
    draws = fam["random"].get("draws", 1) if fam["random"] else 1
    rng = np.random.default_rng([spec.seed, zlib.crc32(fam["name"].encode())])
    points = []
    for combo in product(*(grid[a] for a in axes)):
        for _ in range(draws):
            values: dict[str, tuple[str, Any]] = {}
            for key, value in fam["set"].items():
                values[key] = (fam["origin"].get(key, "set"), value)
            for key, value in zip(axes, combo):
                values[key] = ("grid", value)
            for key, dist in rnd.items():
                values[key] = ("random", _draw(rng, *_distribution(f"random.{key}", dist)))
            points.append(_point(spec, fam["name"], len(points), values))
    return points


def _set(tables: dict, where: str, key: str, value: Any) -> None:
    section, name, index = _parse_key(where, key)
    if name is None:
        tables[section] = copy.deepcopy(_table(where, value))
        return
    table = tables.setdefault(section, {})
    if section == "path" and name == "type" and index is None:
        if not isinstance(value, str) or value not in PATH_DEFAULTS:
            raise ScenarioError(where, f"unknown path type {value!r}; one of {', '.join(PATH_DEFAULTS)}")
        if table.get("type") != value:
            tables["path"] = copy.deepcopy(PATH_DEFAULTS[value])
        return
    if index is None:
        table[name] = copy.deepcopy(value)
        return
    current = table.get(name)
    if not isinstance(current, list) or index >= len(current):
        raise ScenarioError(where, f"{section}.{name} has no entry {index}")
    current[index] = copy.deepcopy(value)


def _point(spec: StudySpec, family: str, index: int, values: dict[str, tuple[str, Any]]) -> ScenarioPoint:
    from problems.scenario import parse_scenario

    tables = copy.deepcopy(spec.base)
    start: dict[str, tuple[str, Any]] = {}
    base_plant = _table("base.plant", tables.pop("plant", {}))
    plant = {k: (f"base.plant.{k}", v) for k, v in base_plant.items()}  # the spec's plant.* override these
    # Path type first (it resets the path table), then the rest in the spec's order.
    ordered = sorted(values.items(), key=lambda kv: kv[0] != "path.type" and kv[0] != "path")
    for key, (origin, value) in ordered:
        where = f"{origin}.{key}"
        section = key.split(".")[0].split("[")[0]
        if section == "start":
            _parse_key(where, key)
            start[key.split(".", 1)[1]] = (where, value)
        elif section == "plant":
            _parse_key(where, key)
            plant[key.split(".", 1)[1]] = (where, value)
        else:
            _set(tables, where, key, value)
    if start:
        _apply_start(tables, start)
    if spec.steps is not None:  # the run's length is the scenario's: `mompc simulate` of its file runs as many steps
        dt = tables.get("mpc", {}).get("dt", 0.1)
        if isinstance(dt, (int, float)) and not isinstance(dt, bool) and dt > 0:
            tables.setdefault("sim", {})["duration"] = spec.steps * float(dt)
    plant_settings = _plant(plant, spec.seed)
    try:
        parse_scenario(copy.deepcopy(tables), name=f"{family}-{index}")
    except ScenarioError as exc:
        raise ScenarioError(_origin(exc.field, values), f"{exc.message} (family {family!r}, scenario {index})") from None
    return ScenarioPoint(family, index, tables, plant_settings, {k: v for k, (_, v) in values.items()})


def _origin(field_name: str, values: dict[str, tuple[str, Any]]) -> str:
    """The spec key a scenario error comes from: the same key, else a key of its section, else the base."""
    section = field_name.split(".")[0]
    keys = {k.split("[")[0]: (o, k) for k, (o, _) in values.items()}
    if field_name in keys:
        o, k = keys[field_name]
        return f"{o}.{k}"
    for plain, (o, k) in keys.items():
        if plain.split(".")[0] == section or (section == "initial" and plain.startswith("start.")):
            return f"{o}.{k}"
    return f"base.{field_name}"


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or abs(value) > 1e12:
        raise ScenarioError(where, f"must be a finite number, got {value!r}")
    return float(value)


def _apply_start(tables: dict, start: dict[str, tuple[str, Any]]) -> None:
    """initial.state from the path: p(s) + offset · n (left normal), heading of p'(s) + error, velocity."""
    from problems.paths import make_path, path_function

    def get(name: str, default: Any) -> tuple[str, Any]:
        return start.get(name, (f"start.{name}", default))

    s_where, s0 = get("s", tables.get("initial", {}).get("s", 0.0))
    s0 = _number(s_where, s0)
    off = _number(*get("offset", 0.0))
    err = _number(*get("heading_error", 0.0))
    v_where, vel = get("velocity", [0.0, 0.0, 0.0])
    if not isinstance(vel, list) or len(vel) != 3:
        raise ScenarioError(v_where, "must be 3 numbers [u, v, r]")
    vel = [_number(v_where, v) for v in vel]
    try:
        p, dp = (np.asarray(a, dtype=float).ravel() for a in path_function(make_path(dict(tables["path"])))(s0)[:2])
    except ScenarioError as exc:
        raise ScenarioError(f"base.{exc.field}", exc.message) from None
    heading = math.atan2(dp[1], dp[0])
    normal = np.array([-math.sin(heading), math.cos(heading)])
    xy = p + off * normal
    initial = tables.setdefault("initial", {})
    initial["state"] = [float(xy[0]), float(xy[1]), heading + err, *vel]
    initial["s"] = s0


def _plant(given: dict[str, tuple[str, Any]], seed: int) -> dict:
    """The [plant] table of a point, checked as a scenario's (problems.scenario.parse_plant): {} when nominal."""
    from problems.scenario import parse_plant

    raw = {name: value for name, (_, value) in given.items()}
    if "noise" in raw:
        raw.setdefault("noise_seed", seed)
    try:
        return parse_plant(raw).as_table()
    except ScenarioError as exc:
        name = exc.field.removeprefix("plant.")
        raise ScenarioError(given[name][0] if name in given else f"base.{exc.field}", exc.message) from None


# -- writing scenarios ------------------------------------------------------------------------
def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError("non-finite number in a scenario")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string is a JSON string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {type(value).__name__} in TOML")


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def to_toml(tables: dict, header: Iterable[str] = ()) -> str:
    """A scenario (or spec) as TOML text: tables of scalars and lists, ``# header`` lines first."""
    lines = [f"# {h}" for h in header]
    scalars = {k: v for k, v in tables.items() if not isinstance(v, dict)}
    for k, v in scalars.items():
        lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for name, table in tables.items():
        if isinstance(table, dict):
            lines += ["", f"[{_toml_key(name)}]"]
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


def scenario_text(point: ScenarioPoint, label: str | None = None, options: dict | None = None) -> str:
    """The generated scenario as a scenario file ``mompc simulate`` accepts, its [plant] table included."""
    header = [f"Generated by mompc study: family {point.family!r}, scenario {point.index}, id {point.scenario_id}."]
    if point.values:
        header.append("Axis values: " + ", ".join(f"{k} = {canonical(v)}" for k, v in point.values.items()))
    tables = point.tables()
    if options:
        tables["solver"] = dict(options)
        header.append(f"Solver options of configuration {label}.")
    return to_toml(tables, header)
