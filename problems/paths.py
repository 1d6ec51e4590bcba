"""Planar reference paths p(s) = (p_x(s), p_y(s)) written with CasADi operations.

Every path is an exact symbolic parametrisation, so its derivatives with respect
to the path parameter s come from automatic differentiation. Angles are in
radians. The path types and their scenario-file keys (defaults in brackets):

``sinusoid``  p(s) = (s, A sin(k s))
              ``amplitude`` A [1], ``wavenumber`` k [1]
``line``      p(s) = (x0 + s cos(theta), y0 + s sin(theta))
              ``origin`` [x0, y0] [[0, 0]], ``heading`` theta [0]
``circle``    p(s) = (cx + R cos(phi + s/R), cy + R sin(phi + s/R))
              ``center`` [cx, cy] [[0, 0]], ``radius`` R (required, > 0),
              ``phase`` phi [-pi/2]; s is arc length, counter-clockwise
``figure8``   p(s) = (a sin(s), a sin(s) cos(s))
              ``size`` a [1] (> 0)
``waypoints`` natural cubic spline through ``points`` [[x0, y0], [x1, y1], ...]
              (at least 3, consecutive points distinct), parametrised by
              cumulative chord length t_0 = 0, t_i = t_{i-1} + |P_i - P_{i-1}|,
              so s is approximately arc length. On [t_i, t_{i+1}]
              p(s) = c3_i d^3 + c2_i d^2 + c1_i d + c0_i with d = s - t_i;
              beyond the ends p continues along the end tangent,
              p(s) = p(t_0) + (s - t_0) p'(t_0) for s < t_0 and likewise past t_n.
              Natural end conditions (p'' = 0 at t_0 and t_n) make that
              straight extension C2 too, so p is C2 and finite for every s.

Usage::

    path = make_path({"type": "circle", "radius": 5.0})
    p, dp, ddp, dddp = path_function(path)(1.0)
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields
from numbers import Real
from typing import Any, Callable, ClassVar, get_type_hints

import casadi as ca
import numpy as np
from scipy.interpolate import CubicSpline

from problems.errors import ScenarioError
from problems.validate import number as _number

Point = tuple[float, float]
Points = tuple[Point, ...]


class Path:
    """A planar path p(s); subclasses are frozen dataclasses of their parameters."""

    kind: ClassVar[str]

    @property
    def params(self) -> dict[str, Any]:
        """The resolved parameters as JSON-ready floats and lists."""

        def plain(value: Any) -> Any:
            return [plain(v) for v in value] if isinstance(value, tuple) else value

        return {f.name: plain(getattr(self, f.name)) for f in fields(self) if f.init}

    def position(self, s: Any) -> Any:
        """The point p(s) as a 2x1 CasADi column; s is an SX/MX scalar or a float."""
        raise NotImplementedError


@dataclass(frozen=True)
class Sinusoid(Path):
    kind: ClassVar[str] = "sinusoid"
    amplitude: float = 1.0
    wavenumber: float = 1.0

    def position(self, s: Any) -> Any:
        return ca.vertcat(s, self.amplitude * ca.sin(self.wavenumber * s))


@dataclass(frozen=True)
class Line(Path):
    kind: ClassVar[str] = "line"
    origin: Point = (0.0, 0.0)
    heading: float = 0.0

    def position(self, s: Any) -> Any:
        x0, y0 = self.origin
        return ca.vertcat(x0 + s * math.cos(self.heading), y0 + s * math.sin(self.heading))


@dataclass(frozen=True)
class Circle(Path):
    kind: ClassVar[str] = "circle"
    radius: float
    center: Point = (0.0, 0.0)
    phase: float = -math.pi / 2

    def __post_init__(self) -> None:
        _require_positive("radius", self.radius)

    def position(self, s: Any) -> Any:
        cx, cy = self.center
        angle = self.phase + s / self.radius
        return ca.vertcat(cx + self.radius * ca.cos(angle), cy + self.radius * ca.sin(angle))


@dataclass(frozen=True)
class Figure8(Path):
    kind: ClassVar[str] = "figure8"
    size: float = 1.0

    def __post_init__(self) -> None:
        _require_positive("size", self.size)

    def position(self, s: Any) -> Any:
        return ca.vertcat(self.size * ca.sin(s), self.size * ca.sin(s) * ca.cos(s))


@dataclass(frozen=True)
class Waypoints(Path):
    """Natural cubic spline (zero curvature at both ends) through the points.

    The natural end condition makes the straight tangent continuation beyond
    the ends C2 as well, so a vehicle that overshoots sees no curvature jump.
    """

    kind: ClassVar[str] = "waypoints"
    points: Points
    knots: np.ndarray = field(init=False, repr=False, compare=False)
    coeffs: np.ndarray = field(init=False, repr=False, compare=False)
    end_slopes: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if len(pts) < 3:
            raise ScenarioError("path.points", f"needs at least 3 points, got {len(pts)}")
        with np.errstate(over="ignore", invalid="ignore"):
            chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if not np.isfinite(np.cumsum(chords)).all():
            raise ScenarioError("path.points", "coordinates too large: the path length overflows")
        if (chords == 0.0).any():
            i = int(np.argmin(chords))
            raise ScenarioError("path.points", f"points {i} and {i + 1} coincide")
        knots = np.concatenate(([0.0], np.cumsum(chords)))
        spline = CubicSpline(knots, pts, bc_type="natural")
        # The object is frozen: derived data is set once here and never changes.
        object.__setattr__(self, "knots", knots)
        object.__setattr__(self, "coeffs", spline.c)  # (4, segments, 2), highest power first
        object.__setattr__(self, "end_slopes", spline(knots[[0, -1]], 1))

    def _cubic(self, i: int, s: Any) -> Any:
        c = self.coeffs[:, i, :]
        d = s - self.knots[i]
        return ca.vertcat(*(((c[0, j] * d + c[1, j]) * d + c[2, j]) * d + c[3, j] for j in range(2)))

    def _tangent(self, end: int, s: Any) -> Any:
        """Straight continuation past the first (end=0) or last (end=-1) point."""
        (x, y), (dx, dy) = self.points[end], self.end_slopes[end]
        d = s - self.knots[end]
        return ca.vertcat(x + dx * d, y + dy * d)

    def position(self, s: Any) -> Any:
        if isinstance(s, Real):
            s = ca.DM(s)
        n = len(self.knots) - 1
        # Nested from the right, so each test needs only an upper bound s < t_{i+1}.
        p = self._tangent(-1, s)
        for i in range(n - 1, -1, -1):
            p = ca.if_else(s < self.knots[i + 1], self._cubic(i, s), p)
        return ca.if_else(s < self.knots[0], self._tangent(0, s), p)


PATH_TYPES: dict[str, type[Path]] = {
    cls.kind: cls for cls in (Sinusoid, Line, Circle, Figure8, Waypoints)
}


def _require_positive(key: str, value: float) -> None:
    if not value > 0:
        raise ScenarioError(f"path.{key}", f"must be > 0, got {value}")


def _point(name: str, value: Any) -> Point:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ScenarioError(name, "must be a list of 2 numbers [x, y]")
    return (_number(name, value[0]), _number(name, value[1]))


def _points(name: str, value: Any) -> Points:
    if not isinstance(value, (list, tuple)):
        raise ScenarioError(name, "must be a list of [x, y] pairs")
    return tuple(_point(name, v) for v in value)


_PARSERS: dict[Any, Callable[[str, Any], Any]] = {float: _number, Point: _point, Points: _points}


def make_path(spec: dict) -> Path:
    """Build a path from the [path] table of a scenario file, e.g. {"type": "circle", "radius": 5.0}.

    Raises ScenarioError with field "path.type" for a missing or unknown type and
    "path.<key>" for an unknown, missing, mistyped, non-finite or out-of-range value.
    """
    if not isinstance(spec, dict):
        raise ScenarioError("path", "must be a table")
    known = ", ".join(sorted(PATH_TYPES))
    if "type" not in spec:
        raise ScenarioError("path.type", f"missing; one of {known}")
    kind = spec["type"]
    if not isinstance(kind, str) or kind not in PATH_TYPES:
        raise ScenarioError("path.type", f"unknown path type {kind!r}; one of {known}")
    cls = PATH_TYPES[kind]
    params = [f for f in fields(cls) if f.init]
    names = {f.name for f in params}
    for key in spec:
        if key != "type" and key not in names:
            raise ScenarioError(f"path.{key}", f"unknown key for a {kind} path; keys: {', '.join(sorted(names))}")
    hints = get_type_hints(cls)
    kwargs = {}
    for f in params:
        if f.name in spec:
            kwargs[f.name] = _PARSERS[hints[f.name]](f"path.{f.name}", spec[f.name])
        elif f.default is MISSING:
            raise ScenarioError(f"path.{f.name}", f"required for a {kind} path")
    return cls(**kwargs)


def path_derivatives(path: Path, s: Any) -> tuple[Any, Any, Any, Any]:
    """Symbolic (p, dp, ddp, dddp): p(s) and its first three s-derivatives, each 2x1, by AD.

    s must be a scalar SX or MX symbol.
    """
    p = path.position(s)
    dp = ca.jacobian(p, s)
    ddp = ca.jacobian(dp, s)
    dddp = ca.jacobian(ddp, s)
    return p, dp, ddp, dddp


def path_function(path: Path) -> ca.Function:
    """casadi.Function('path', [s], [p, dp, ddp, dddp]) for numeric evaluation."""
    s = ca.SX.sym("s")
    return ca.Function("path", [s], list(path_derivatives(path, s)), ["s"], ["p", "dp", "ddp", "dddp"])
