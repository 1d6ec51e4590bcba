"""Tests for problems.paths: AD derivatives, closed forms, spline properties, bad specs."""

from __future__ import annotations

import json
import math
from typing import Callable

import casadi as ca
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from problems.errors import ScenarioError
from problems.paths import PATH_TYPES, Path, make_path, path_derivatives, path_function

POINTS = [[0.0, 0.0], [2.0, 1.0], [4.0, 0.0], [5.0, -2.0], [7.0, -1.5]]
KNOTS = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(POINTS, axis=0), axis=1))))
LENGTH = KNOTS[-1]

SPECS = [
    {"type": "sinusoid"},
    {"type": "sinusoid", "amplitude": 1.5, "wavenumber": 2.0},
    {"type": "line"},
    {"type": "line", "origin": [1.0, -2.0], "heading": 0.7},
    {"type": "circle", "radius": 5.0},
    {"type": "circle", "radius": 2.0, "center": [10.0, -3.0], "phase": 0.3},
    {"type": "figure8"},
    {"type": "figure8", "size": 2.5},
    {"type": "waypoints", "points": POINTS},
]
S_VALUES = [-2.0, -0.3, 0.0, 0.9, 2.5, 7.0]
# Waypoints: segment midpoints (away from the knots, where dddp jumps) and beyond both ends.
S_WAYPOINTS = [*(0.5 * (KNOTS[:-1] + KNOTS[1:])), 0.3, -1.5, -0.01, LENGTH + 0.01, LENGTH + 2.0]


def evaluate(path: Path, s: float) -> list[np.ndarray]:
    return [v.full().ravel() for v in path_function(path)(s)]


def position(path: Path, s: float) -> np.ndarray:
    return np.asarray(path.position(s).full()).ravel()


def curvature(dp: np.ndarray, ddp: np.ndarray) -> float:
    return (dp[0] * ddp[1] - dp[1] * ddp[0]) / np.linalg.norm(dp) ** 3


@pytest.mark.parametrize("spec", SPECS, ids=lambda spec: str(spec))
def test_ad_derivatives_match_central_differences(spec: dict) -> None:
    # Step h = 1e-3: truncation is O(h^2 |p^(5)|) <~ 1e-5 here and rounding of the
    # third difference is about eps |p| / h^3 <~ 1e-5, so atol 1e-4 leaves a margin.
    path = make_path(spec)
    h = 1e-3
    for s in S_WAYPOINTS if spec["type"] == "waypoints" else S_VALUES:
        pm2, pm1, p0, pp1, pp2 = (position(path, s + k * h) for k in (-2, -1, 0, 1, 2))
        fd = [
            p0,
            (pp1 - pm1) / (2 * h),
            (pp1 - 2 * p0 + pm1) / h**2,
            (pp2 - 2 * pp1 + 2 * pm1 - pm2) / (2 * h**3),
        ]
        for order, (ad, approx) in enumerate(zip(evaluate(path, s), fd)):
            np.testing.assert_allclose(ad, approx, rtol=1e-5, atol=1e-4, err_msg=f"order {order} at s={s}")


def closed_form(spec: dict, s: float) -> np.ndarray:
    kind = spec["type"]
    if kind == "sinusoid":
        return np.array([s, spec.get("amplitude", 1.0) * math.sin(spec.get("wavenumber", 1.0) * s)])
    if kind == "line":
        (x0, y0), th = spec.get("origin", [0.0, 0.0]), spec.get("heading", 0.0)
        return np.array([x0 + s * math.cos(th), y0 + s * math.sin(th)])
    if kind == "circle":
        (cx, cy), r = spec.get("center", [0.0, 0.0]), spec["radius"]
        angle = spec.get("phase", -math.pi / 2) + s / r
        return np.array([cx + r * math.cos(angle), cy + r * math.sin(angle)])
    a = spec.get("size", 1.0)
    return np.array([a * math.sin(s), a * math.sin(s) * math.cos(s)])


@pytest.mark.parametrize("spec", [s for s in SPECS if s["type"] != "waypoints"], ids=lambda spec: str(spec))
def test_positions_match_closed_forms(spec: dict) -> None:
    path = make_path(spec)
    for s in S_VALUES:
        np.testing.assert_allclose(evaluate(path, s)[0], closed_form(spec, s), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(position(path, s), closed_form(spec, s), rtol=1e-12, atol=1e-12)


def test_circle_unit_speed_and_curvature() -> None:
    for radius in (0.5, 2.0, 5.0):
        path = make_path({"type": "circle", "radius": radius, "center": [1.0, 2.0], "phase": 0.4})
        for s in S_VALUES:
            _, dp, ddp, _ = evaluate(path, s)
            assert np.linalg.norm(dp) == pytest.approx(1.0, abs=1e-12)
            assert curvature(dp, ddp) == pytest.approx(1.0 / radius, rel=1e-12)


def test_circle_default_phase_starts_below_center() -> None:
    p, dp, _, _ = evaluate(make_path({"type": "circle", "radius": 3.0}), 0.0)
    np.testing.assert_allclose(p, [0.0, -3.0], atol=1e-12)
    np.testing.assert_allclose(dp, [1.0, 0.0], atol=1e-12)


def test_line_has_zero_curvature() -> None:
    path = make_path({"type": "line", "origin": [1.0, -2.0], "heading": 0.7})
    for s in S_VALUES:
        _, dp, ddp, dddp = evaluate(path, s)
        assert np.linalg.norm(dp) == pytest.approx(1.0)
        assert curvature(dp, ddp) == 0.0
        np.testing.assert_array_equal(dddp, 0.0)


@pytest.fixture(scope="module")
def spline() -> tuple[Path, ca.Function]:
    path = make_path({"type": "waypoints", "points": POINTS})
    return path, path_function(path)


def test_waypoints_pass_through_points(spline) -> None:
    path, f = spline
    for t, point in zip(KNOTS, POINTS):
        np.testing.assert_allclose(f(t)[0].full().ravel(), point, atol=1e-12)


def test_waypoints_c2_at_knots(spline) -> None:
    _, f = spline
    eps = 1e-9  # the derivatives move by O(eps) across it, far below the tolerance
    jumps = []
    for t in KNOTS:
        left = [v.full().ravel() for v in f(t - eps)]
        right = [v.full().ravel() for v in f(t + eps)]
        for order in range(3):
            np.testing.assert_allclose(left[order], right[order], atol=1e-7, err_msg=f"order {order} at t={t}")
        jumps.append(np.linalg.norm(left[3] - right[3]))
    # Piecewise for real: the third derivative is discontinuous at the interior knots.
    assert min(jumps[1:-1]) > 1e-3


def test_waypoints_natural_spline_with_tangent_extension(spline) -> None:
    path, f = spline
    reference = CubicSpline(KNOTS, POINTS, bc_type="natural")
    # The end knot itself belongs to the straight extension (dddp = 0 there), see the C2 test.
    for s in np.linspace(0.0, LENGTH, 23)[:-1]:
        for order, value in enumerate(f(s)):
            np.testing.assert_allclose(value.full().ravel(), reference(s, order), atol=1e-10)
    for end, outside in ((0.0, [-0.5, -3.0]), (LENGTH, [LENGTH + 0.5, LENGTH + 3.0])):
        p_end, dp_end = (reference(end, k) for k in (0, 1))
        for s in outside:
            p, dp, ddp, dddp = (v.full().ravel() for v in f(s))
            np.testing.assert_allclose(p, p_end + (s - end) * dp_end, atol=1e-10)
            np.testing.assert_allclose(dp, dp_end, atol=1e-10)
            np.testing.assert_array_equal(ddp, 0.0)
            np.testing.assert_array_equal(dddp, 0.0)


def test_waypoints_mx_and_float_agree_with_sx(spline) -> None:
    path, f = spline
    s = ca.MX.sym("s")
    f_mx = ca.Function("path_mx", [s], list(path_derivatives(path, s)))
    for t in S_WAYPOINTS:
        for a, b in zip(f(t), f_mx(t)):
            np.testing.assert_allclose(a.full(), b.full(), atol=1e-12)
        np.testing.assert_allclose(position(path, t), f(t)[0].full().ravel(), atol=1e-12)


# -- Evaluation of the spline: one segment found by bisection, not a chain over all of them.

def reference_spline(points) -> tuple[np.ndarray, Callable[[float], list[np.ndarray]]]:
    """(knots, s -> [p, dp, ddp, dddp]) from the definition, independently of problems.paths.

    Natural cubic spline (scipy) in cumulative chord length; segment i holds
    t_i <= s < t_{i+1}; outside [t_0, t_n) the straight line along the end tangent.
    """
    pts = np.asarray(points, dtype=float)
    knots = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
    spline = CubicSpline(knots, pts, bc_type="natural")

    def evaluate(s: float) -> list[np.ndarray]:
        if knots[0] <= s < knots[-1]:
            return [spline(s, order) for order in range(4)]
        end = knots[0] if s < knots[0] else knots[-1]
        p_end, dp_end = spline(end), spline(end, 1)
        return [p_end + (s - end) * dp_end, dp_end, np.zeros(2), np.zeros(2)]

    return knots, evaluate


def irregular_points(n: int, seed: int = 3) -> list[list[float]]:
    """n points with uneven spacing (0.05 to 3) and sharp turns."""
    rng = np.random.default_rng(seed)
    steps = rng.uniform(0.05, 3.0, n - 1) * np.exp(1j * rng.uniform(-2.0, 2.0, n - 1).cumsum())
    z = np.concatenate(([0.0], np.cumsum(steps)))
    return np.column_stack([z.real, z.imag]).tolist()


def spline_samples(knots: np.ndarray) -> list[float]:
    """Every knot, the doubles either side of it, segment midpoints, and both sides beyond the ends."""
    inside = [*knots, *np.nextafter(knots, -np.inf), *np.nextafter(knots, np.inf), *(0.5 * (knots[:-1] + knots[1:]))]
    t0, tn = knots[0], knots[-1]
    return [*inside, t0 - 1e-9, t0 - 0.5, t0 - 40.0, tn + 1e-9, tn + 0.5, tn + 40.0, tn + 1e4]


@pytest.mark.parametrize("points", [POINTS, irregular_points(40)], ids=["5 points", "40 irregular points"])
def test_waypoints_match_reference_spline_with_derivatives(points) -> None:
    path = make_path({"type": "waypoints", "points": points})
    knots, reference = reference_spline(points)
    samples = spline_samples(knots)
    expected = [reference(s) for s in samples]
    scale = [max(1.0, max(np.abs(e[order]).max() for e in expected)) for order in range(4)]
    s_mx = ca.MX.sym("s")
    f_sx, f_mx = path_function(path), ca.Function("path_mx", [s_mx], list(path_derivatives(path, s_mx)))
    for s, exp in zip(samples, expected):
        for f in (f_sx, f_mx):
            for order, value in enumerate(f(s)):
                np.testing.assert_allclose(value.full().ravel(), exp[order], rtol=1e-12, atol=1e-12 * scale[order],
                                           err_msg=f"{f.name()}: order {order} at s={s!r}")
        np.testing.assert_allclose(position(path, s), exp[0], rtol=1e-12, atol=1e-12 * scale[0],
                                   err_msg=f"float s={s!r}")
        # The straight pieces are exactly straight (values, not just within the tolerance).
        if not knots[0] <= s < knots[-1]:
            _, _, ddp, dddp = f_sx(s)
            np.testing.assert_array_equal(ddp.full(), 0.0)
            np.testing.assert_array_equal(dddp.full(), 0.0)


def test_waypoints_second_order_ad_through_segment_selection() -> None:
    """Reverse and forward AD of a function of p(s(x)) agree with the chain rule on the reference.

    The segment choice is piecewise constant in s: no derivative of the lookup may
    appear in the graphs (it would be zero at best, and costly at every order).
    """
    points = irregular_points(25, seed=7)
    path = make_path({"type": "waypoints", "points": points})
    knots, reference = reference_spline(points)
    x = ca.SX.sym("x", 2)
    s = x[0] + 0.5 * x[1] ** 2
    p = path.position(s)
    g = ca.sumsqr(p)
    grad, hess = ca.gradient(g, x), ca.hessian(g, x)[0]
    jac3 = ca.jacobian(ca.jacobian(ca.jacobian(p, x), x), x)  # forward over forward over forward
    for expr in (grad, hess, jac3):
        assert "fwd" not in str(expr) and "adj" not in str(expr)
    f = ca.Function("f", [x], [grad, hess])
    for s_value in [*knots[1:-1], *(0.5 * (knots[:-1] + knots[1:])), -2.0, knots[-1] + 3.0]:
        xv = np.array([s_value - 0.5 * 0.8**2, 0.8])
        p0, p1, p2, _ = reference(s_value)
        dg, ddg = 2 * p0 @ p1, 2 * (p1 @ p1 + p0 @ p2)
        ds, dds = np.array([1.0, xv[1]]), np.array([[0.0, 0.0], [0.0, 1.0]])
        grad_v, hess_v = (v.full() for v in f(xv))
        np.testing.assert_allclose(grad_v.ravel(), dg * ds, rtol=1e-10, atol=1e-10 * max(1.0, abs(dg)))
        np.testing.assert_allclose(hess_v, ddg * np.outer(ds, ds) + dg * dds, rtol=1e-10,
                                   atol=1e-10 * max(1.0, abs(ddg), abs(dg)))


def test_waypoints_compiled_code_agrees(tmp_path, monkeypatch) -> None:
    from solvers.compiled import compile_function

    monkeypatch.setenv("MOMPC_CACHE_DIR", str(tmp_path))
    path = make_path({"type": "waypoints", "points": irregular_points(30)})
    f = path_function(path)
    compiled = compile_function(f)
    if compiled is None:
        pytest.skip("no C compiler")
    for s in spline_samples(path.knots):
        for a, b in zip(f(s), compiled(s)):
            np.testing.assert_array_equal(a.full(), b.full())


def _sinusoid_waypoints(n: int) -> list[list[float]]:
    x = 0.5 * np.arange(n)
    return np.column_stack([x, 2.0 * np.sin(0.05 * x)]).tolist()


def _waypoints_problem(n: int):
    from problems.build import build_problem
    from problems.scenario import parse_scenario

    return build_problem(parse_scenario({
        "path": {"type": "waypoints", "points": _sinusoid_waypoints(n)},
        "mpc": {"formulation": "ws", "horizon": 10},
        "initial": {"state": [0.0, -0.5, 0.0, 0.0, 0.0, 0.0]},
    }))


def _graph_size(pb) -> int:
    """SX nodes of the OCP's dynamics and residual functions, where every use of the path sits."""
    funs = [pb.ocp.dynamics, *(f for obj in pb.ocp.objectives for f in (obj.stage_residual, obj.terminal_residual))]
    return sum(f.n_nodes() for f in funs)


def test_waypoints_1000_points_bounded_graph_and_ipopt_solves() -> None:
    from problems.ocp import Scalarization
    from solvers import make_solver

    small, large = _waypoints_problem(100), _waypoints_problem(1000)
    # A chain over the segments would make these ten times larger; the lookup keeps them equal.
    assert _graph_size(large) < 1.5 * _graph_size(small)
    assert path_function(large.scenario.path).n_nodes() < 1.5 * path_function(small.scenario.path).n_nodes()
    assert large.ocp.N == 10
    z0, P, guess = large.start()
    result = make_solver("ipopt").solve(large.ocp, z0, P, Scalarization((0.5, 0.5)), guess)
    assert result.success, result.status
    assert np.isfinite(result.J).all()


@pytest.mark.parametrize("spec", SPECS, ids=lambda spec: str(spec))
def test_params_are_resolved_and_round_trip(spec: dict) -> None:
    path = make_path(spec)
    assert path.kind == spec["type"]
    assert isinstance(path, PATH_TYPES[spec["type"]])
    json.dumps(path.params)
    assert make_path({"type": path.kind, **path.params}) == path


def test_defaults_filled_in() -> None:
    assert make_path({"type": "circle", "radius": 5}).params == {
        "radius": 5.0,
        "center": [0.0, 0.0],
        "phase": -math.pi / 2,
    }
    assert make_path({"type": "sinusoid"}).params == {"amplitude": 1.0, "wavenumber": 1.0}


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        ({}, "path.type"),
        ({"radius": 5.0}, "path.type"),
        ({"type": "spiral"}, "path.type"),
        ({"type": 3}, "path.type"),
        ({"type": "line", "radius": 1.0}, "path.radius"),
        ({"type": "circle"}, "path.radius"),
        ({"type": "circle", "radius": 0.0}, "path.radius"),
        ({"type": "circle", "radius": -1.0}, "path.radius"),
        ({"type": "circle", "radius": True}, "path.radius"),
        ({"type": "sinusoid", "amplitude": float("nan")}, "path.amplitude"),
        ({"type": "sinusoid", "amplitude": float("inf")}, "path.amplitude"),
        ({"type": "sinusoid", "wavenumber": "2"}, "path.wavenumber"),
        ({"type": "line", "origin": [0.0, 0.0, 0.0]}, "path.origin"),
        ({"type": "line", "origin": "0, 0"}, "path.origin"),
        ({"type": "circle", "radius": 1.0, "center": [0.0, None]}, "path.center"),
        ({"type": "figure8", "size": 0.0}, "path.size"),
        ({"type": "waypoints"}, "path.points"),
        ({"type": "waypoints", "points": [[0.0, 0.0], [1.0, 1.0]]}, "path.points"),
        ({"type": "waypoints", "points": [[0, 0], [1, 1], [1, 1], [2, 0]]}, "path.points"),
        ({"type": "waypoints", "points": [[0, 0], [1, "a"], [2, 0]]}, "path.points"),
    ],
    ids=lambda x: str(x),
)
def test_bad_specs_raise(spec: dict, field: str) -> None:
    with pytest.raises(ScenarioError) as info:
        make_path(spec)
    assert info.value.field == field
    assert info.value.message


def test_missing_radius_message() -> None:
    with pytest.raises(ScenarioError, match="required for a circle path"):
        make_path({"type": "circle"})
