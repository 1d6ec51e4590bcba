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
              so s is approximately arc length. On [t_i, t_{i+1})
              p(s) = c3_i d^3 + c2_i d^2 + c1_i d + c0_i with d = s - t_i;
              beyond the ends p continues along the end tangent,
              p(s) = p(t_0) + (s - t_0) p'(t_0) for s < t_0 and likewise from t_n on.
              Natural end conditions (p'' = 0 at t_0 and t_n) make that
              straight extension C2 too, so p is C2 and finite for every s.
              The segment is found by bisection (``Waypoints.segment``), so an
              evaluation costs O(log n) and adds O(1) nodes to an expression
              graph, whatever the number of points.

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

# 10 000 points build and solve (IPOPT, N = 10) in 0.8 s of CPU and 120 MB; 100 000 took 9 s (measured).
MAX_WAYPOINTS = 10_000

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

    Evaluation: the real line is cut into n + 2 pieces, the straight continuation
    before t_0 (piece 0), the cubics on [t_i, t_{i+1}) (piece i + 1) and the
    straight continuation from t_n on (piece n + 1), each written as the cubic
    ((c3 d + c2) d + c1) d + c0 in d = s - base (c3 = c2 = 0 on the straight
    pieces). ``segment`` is a CasADi function that finds the piece of s by
    bisection over the knots (``ca.low``) and returns its row of the table: base
    and coefficients. Inside an SX graph it is one call node, which is why an
    evaluation adds O(1) nodes for any number of points.

    The row is piecewise constant in s, so the derivatives of p(s) are those of
    the cubic in d alone. AD must therefore see the row as a constant: each entry
    v travels as two integer-valued doubles, v = m 2^e, and is rebuilt as
    floor(m) 2^floor(e), which is v bit for bit (floor is the identity on integers)
    with a structurally zero derivative. So no derivative of ``segment`` is ever
    formed, at any order, forward or reverse: the graphs of the derivatives of p
    and of an NLP's Hessian hold just the one call node of p. (Differentiating the
    call itself would add a call node per derivative order, and CasADi 3.8 gives
    NaN in forward mode for a call whose derivative is structurally zero.) The
    values equal those of an n-deep if_else chain over the segments, bit for bit.
    """

    kind: ClassVar[str] = "waypoints"
    points: Points
    knots: np.ndarray = field(init=False, repr=False, compare=False)
    coeffs: np.ndarray = field(init=False, repr=False, compare=False)
    end_slopes: np.ndarray = field(init=False, repr=False, compare=False)
    # (n + 2, 9): per piece [base, c3_x, c2_x, c1_x, c0_x, c3_y, c2_y, c1_y, c0_y]
    table: np.ndarray = field(init=False, repr=False, compare=False)
    segment: ca.Function = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if len(pts) < 3:
            raise ScenarioError("path.points", f"needs at least 3 points, got {len(pts)}")
        if len(pts) > MAX_WAYPOINTS:
            raise ScenarioError("path.points", f"at most {MAX_WAYPOINTS} points, got {len(pts)}")
        with np.errstate(over="ignore", invalid="ignore"):
            chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if not np.isfinite(np.cumsum(chords)).all():
            raise ScenarioError("path.points", "coordinates too large: the path length overflows")
        if (chords == 0.0).any():
            i = int(np.argmin(chords))
            raise ScenarioError("path.points", f"points {i} and {i + 1} coincide")
        knots = np.concatenate(([0.0], np.cumsum(chords)))
        spline = CubicSpline(knots, pts, bc_type="natural")
        end_slopes = spline(knots[[0, -1]], 1)
        n = len(knots) - 1
        table = np.zeros((n + 2, 9))
        table[1:-1, 0] = knots[:-1]
        table[1:-1, 1:5] = spline.c[:, :, 0].T
        table[1:-1, 5:9] = spline.c[:, :, 1].T
        for row, end in ((0, 0), (n + 1, -1)):
            (x, y), (dx, dy) = pts[end], end_slopes[end]
            table[row] = [knots[end], 0.0, 0.0, dx, x, 0.0, 0.0, dy, y]
        # The object is frozen: derived data is set once here and never changes.
        object.__setattr__(self, "knots", knots)
        object.__setattr__(self, "coeffs", spline.c)  # (4, segments, 2), highest power first
        object.__setattr__(self, "end_slopes", end_slopes)
        object.__setattr__(self, "table", table)
        object.__setattr__(self, "segment", _segment_function(knots, table))

    def position(self, s: Any) -> Any:
        if isinstance(s, Real):
            s = ca.DM(s)
        row = self.segment(s)
        v = ca.floor(row[:9]) * 2 ** ca.floor(row[9:])  # == the table's row, with zero derivative
        d = s - v[0]
        return ca.vertcat(*(((v[4 * j + 1] * d + v[4 * j + 2]) * d + v[4 * j + 3]) * d + v[4 * j + 4]
                            for j in range(2)))


def _segment_function(knots: np.ndarray, table: np.ndarray) -> ca.Function:
    """casadi.Function s -> (m, e) (18x1): row k of ``table`` as v = m 2^e, k the piece of s.

    Piece k holds s with grid[k] <= s < grid[k+1] on the grid (-inf, t_0, ..., t_n, inf),
    by bisection. Each v is split exactly into integers: m with |m| < 2^53 and
    e >= -1074, the exponent of the smallest subnormal, so that 2^e is a double.
    """
    _, exponent = np.frexp(table)
    e = np.maximum(exponent - 53, -1074)
    m = np.ldexp(table, -e)
    assert np.array_equal(np.floor(m), m, equal_nan=True) and np.array_equal(np.ldexp(m, e), table, equal_nan=True)
    grid = np.concatenate(([-np.inf], knots, [np.inf]))
    s = ca.MX.sym("s")
    k = ca.low(ca.DM(grid), s, {"lookup_mode": "binary"})
    rows = ca.MX(ca.DM(np.concatenate([m, e.astype(float)], axis=1).T))  # (18, n + 2)
    # never_inline: an SX caller keeps it as one call node (it has no SX form anyway).
    return ca.Function("waypoints_segment", [s], [rows[:, k]], ["s"], ["row"], {"never_inline": True})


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
