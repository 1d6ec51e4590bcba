"""The compiled C/GMRES update (solvers.pmp.cgmres_step): its sweeps, one update against a NumPy reference.

A small OCP (two states, two inputs, one of them bounded on one side only, stage weights that change
along the horizon) keeps the C build short; the backend's closed loops are in tests/test_pmp.py, but
for the Newton corrections of an update that drifted (a closed loop with measurement noise), here.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from bench.closed_loop import run_closed_loop
from problems.errors import ScenarioError
from problems.ocp import OCP
from solvers import make_solver
from solvers.pmp.bounds import FRACTION_TO_BOUNDARY
from solvers.pmp.cgmres import Continuation, continuation, krylov_dimension
from solvers.pmp.cgmres_step import sweeps
from tests.helpers import problem_for, toy_ocp

N = 6
GAMMA = 1e-3



def _barrier_solution(ocp: OCP, x0: np.ndarray, P: np.ndarray, c: np.ndarray, u: np.ndarray) -> np.ndarray:
    """vec U solving H_ω = 0 (17e): damped Newton with the exact Hessian, strictly inside the bounds."""
    grad = _objective_gradient(ocp, x0, P, c)
    for _ in range(60):
        g, H = (np.asarray(a) for a in grad(u))
        lo, hi, grad_b, curv_b = _barrier(ocp, u)
        F = g.ravel() + grad_b
        if np.max(np.abs(F)) < 1e-12:
            break
        d = np.linalg.solve(H + np.diag(curv_b), -F)
        with np.errstate(divide="ignore"):
            t = min(1.0, FRACTION_TO_BOUNDARY * np.min(np.concatenate([np.where(d < 0, lo / -d, np.inf),
                                                                       np.where(d > 0, hi / d, np.inf)])))
        u = u + t * d
    assert np.max(np.abs(F)) < 1e-12
    return u


@pytest.fixture(scope="module")
def toy():
    """The OCP and the inputs of one update: the barrier solution off by 1e-2, random memory and curvature.

    Under "far", inputs drawn at random in the box instead: there the fraction-to-boundary rule clips.
    """
    ocp = toy_ocp(N)
    rng = np.random.default_rng(3)
    x0, P, c = np.array([0.4, -0.2]), np.linspace(0.0, 0.5, N + 1)[None, :], np.array([0.7, 0.3])
    u = _barrier_solution(ocp, x0, P, c, np.zeros(2 * N))
    data = {"U": (u + 1e-2 * rng.normal(size=u.size)).reshape(2, N, order="F"), "x0": x0, "P": P, "c": c,
            "F_prev": 1e-2 * rng.normal(size=2 * N), "D": rng.uniform(0.05, 2.0, 2 * N),
            "far": np.vstack([rng.uniform(-0.9, 0.9, N), rng.uniform(-1.5, 0.7, N)])}
    return ocp, data


def _clipped(ocp: OCP, U: np.ndarray, u_new: np.ndarray) -> int:
    """How many components the fraction-to-boundary rule shortened."""
    lo, hi, _, _ = _barrier(ocp, U.ravel(order="F"))
    du = u_new - U.ravel(order="F")
    return int(np.sum(np.isclose(du, -FRACTION_TO_BOUNDARY * lo, rtol=1e-12, atol=0)
                      | np.isclose(du, FRACTION_TO_BOUNDARY * hi, rtol=1e-12, atol=0)))


def _objective_gradient(ocp: OCP, x0: np.ndarray, P: np.ndarray, c: np.ndarray) -> ca.Function:
    """vec U → ∇_U Σ c_i J_i of the single-shooting problem, by CasADi's AD (no sweeps)."""
    U = ca.SX.sym("U", ocp.nu, ocp.N)
    Z = [ca.DM(x0)]
    for k in range(ocp.N):
        Z.append(ocp.dynamics(Z[-1], U[:, k]))
    J = ocp.objective_expressions(ca.horzcat(*Z), U, ca.DM(P))
    f = sum(ci * Ji for ci, Ji in zip(c, J))
    return ca.Function("grad", [ca.vec(U)], [ca.gradient(f, ca.vec(U)), ca.hessian(f, ca.vec(U))[0]])


def _barrier(ocp: OCP, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lo, hi, −γ ∇(b1 + b2), γ (1/lo² + 1/hi²)) for vec U; infinite bounds give infinite gaps."""
    lo, hi = u - np.tile(ocp.lbu, ocp.N), np.tile(ocp.ubu, ocp.N) - u
    return lo, hi, GAMMA / hi - GAMMA / lo, GAMMA / lo**2 + GAMMA / hi**2


def _reference_update(ocp: OCP, d: dict, k: int, zeta_dt: float, h: float) -> tuple[np.ndarray, float]:
    """C/GMRES(k) in NumPy, iteration by iteration: (u⁺, ‖b − A y‖) with the least squares by lstsq."""
    model = sweeps(ocp)[0]
    x0, P, c = d["x0"], d["P"], d["c"]

    def F_model(v: np.ndarray) -> np.ndarray:
        return np.asarray(model(v, x0, P, c)).ravel()

    u = d["U"].ravel(order="F")
    nu = ocp.nu
    lo, hi, grad_b, curv_b = _barrier(ocp, u)
    Fm0 = F_model(u)
    F_prev = d["F_prev"]
    b = -(Fm0 + grad_b) + (1 - zeta_dt) * np.concatenate([F_prev[nu:], F_prev[-nu:]])
    M = d["D"] + curv_b

    def A(v: np.ndarray) -> np.ndarray:
        w = v / M
        size = np.linalg.norm(w)
        return (F_model(u + (h / size) * w) - Fm0) * (size / h) + curv_b * w

    beta = np.linalg.norm(b)
    V = [b / beta]
    H = np.zeros((k + 1, k))
    for j in range(k):
        w = A(V[j])
        Vm = np.column_stack(V)
        c1 = Vm.T @ w
        w = w - Vm @ c1
        c2 = Vm.T @ w
        w = w - Vm @ c2
        H[: j + 1, j] = c1 + c2
        H[j + 1, j] = np.linalg.norm(w)
        V.append(w / H[j + 1, j])
    rhs = np.zeros(k + 1)
    rhs[0] = beta
    y = np.linalg.lstsq(H, rhs, rcond=None)[0]
    du = np.column_stack(V[:k]) @ y / M
    du = np.clip(du, -FRACTION_TO_BOUNDARY * lo, FRACTION_TO_BOUNDARY * hi)
    return u + du, float(np.linalg.norm(rhs - H @ y))


def test_sweeps_are_the_gradient_of_the_objective(toy):
    """The forward sweep (17a) and the discrete adjoint (17c): F_model = ∇_U Σ c_i J_i, Z the rollout."""
    ocp, d = toy
    model, full = sweeps(ocp)
    u = d["U"].ravel(order="F")
    grad = np.asarray(_objective_gradient(ocp, d["x0"], d["P"], d["c"])(u)[0]).ravel()
    Fm, Z, Lam, J = (np.asarray(a) for a in full(u, d["x0"], d["P"], d["c"]))
    np.testing.assert_allclose(Fm.ravel(), grad, rtol=0, atol=1e-12 * np.max(np.abs(grad)))
    np.testing.assert_array_equal(np.asarray(model(u, d["x0"], d["P"], d["c"])).ravel(), Fm.ravel())
    np.testing.assert_allclose(Z.T, ocp.rollout(d["x0"], d["U"].T), rtol=0, atol=1e-14)
    np.testing.assert_allclose(J.ravel(), ocp.evaluate(Z.T, d["U"].T, d["P"].T), rtol=1e-13)
    assert Lam.shape == (ocp.nx, ocp.N + 1)


@pytest.mark.parametrize("k,zeta_dt,start,jit", [(5, 0.4, "near", True), (2 * N, 1.0, "near", False),
                                                 (5, 1.0, "far", True)])
def test_compiled_update_is_the_reference_gmres(toy, k, zeta_dt, start, jit):
    """The one call gives the NumPy reference's update and GMRES residual, and the outputs at u⁺."""
    ocp, d = toy
    if start == "far":
        d = {**d, "U": d["far"]}
    update = Continuation(ocp, k, jit=jit)
    h = 1e-6
    r = update(d["U"], d["x0"], d["P"], d["c"], d["F_prev"], d["D"], GAMMA, zeta_dt, h)
    u_ref, res_ref = _reference_update(ocp, d, k, zeta_dt, h)
    du, du_ref = r.U.ravel(order="F") - d["U"].ravel(order="F"), u_ref - d["U"].ravel(order="F")
    assert np.max(np.abs(du - du_ref)) <= 1e-9 * np.max(np.abs(du_ref))  # measured 2e-15 … 2e-14
    assert (_clipped(ocp, d["U"], u_ref) > 0) == (start == "far")
    assert abs(r.gmres_residual - res_ref) <= 1e-9 * np.linalg.norm(du_ref) + 1e-12
    # Everything else is evaluated at u⁺.
    u = r.U.ravel(order="F")
    lo, hi, grad_b, _ = _barrier(ocp, u)
    Fm, Z, Lam, J = (np.asarray(a) for a in sweeps(ocp)[1](u, d["x0"], d["P"], d["c"]))
    F = Fm.ravel() + grad_b
    np.testing.assert_allclose(r.F.ravel(order="F"), F, rtol=0, atol=1e-12 * np.max(np.abs(F)))
    np.testing.assert_allclose(r.Z, Z, rtol=0, atol=1e-13)
    np.testing.assert_allclose(r.Lam, Lam, rtol=0, atol=1e-12 * np.max(np.abs(Lam)))
    np.testing.assert_allclose(r.J, J.ravel(), rtol=1e-13)
    np.testing.assert_allclose(r.lam_u.ravel(order="F"), grad_b, rtol=1e-13)
    finite = np.isfinite(lo), np.isfinite(hi)
    barrier = np.sum(np.log(lo[finite[0]])) + np.sum(np.log(hi[finite[1]]))
    assert abs(r.Phi - (d["c"] @ J.ravel() - GAMMA * barrier)) <= 1e-13 * max(1.0, abs(r.Phi))
    assert r.stationarity == np.max(np.abs(r.F))
    assert np.all(lo > 0) and np.all(hi > 0)


def test_full_krylov_space_gives_the_newton_step(toy):
    """k = N·nu, ζΔt = 1, no memory: Newton's step on H_ω = 0 (forward differences aside), then the clip."""
    ocp, d = toy
    n = ocp.N * ocp.nu
    update = Continuation(ocp, n, jit=False)
    r = update(d["U"], d["x0"], d["P"], d["c"], np.zeros(n), d["D"], GAMMA, 1.0, 1e-6)
    u = d["U"].ravel(order="F")
    grad, hess = (np.asarray(a) for a in _objective_gradient(ocp, d["x0"], d["P"], d["c"])(u))
    lo, hi, grad_b, curv_b = _barrier(ocp, u)
    step = np.linalg.solve(hess + np.diag(curv_b), -(grad.ravel() + grad_b))
    step = np.clip(step, -FRACTION_TO_BOUNDARY * lo, FRACTION_TO_BOUNDARY * hi)
    du = r.U.ravel(order="F") - u
    assert np.max(np.abs(du - step)) <= 1e-5 * np.max(np.abs(step))
    assert r.gmres_residual <= 1e-8 * np.linalg.norm(grad)


def test_virtual_machine_and_c_agree(toy):
    """jit=False (CasADi's virtual machine) and the compiled library: the same update to rounding."""
    ocp, d = toy
    args = (d["U"], d["x0"], d["P"], d["c"], d["F_prev"], d["D"], GAMMA, 0.4, 1e-6)
    compiled = Continuation(ocp, 5, jit=True)
    a, b = compiled(*args), Continuation(ocp, 5, jit=False)(*args)
    assert not Continuation(ocp, 5, jit=False).compiled
    np.testing.assert_allclose(a.U, b.U, rtol=0, atol=1e-13)
    np.testing.assert_allclose(a.F, b.F, rtol=0, atol=1e-10 * np.max(np.abs(b.F)))


def test_krylov_dimension_option_and_rule():
    """An explicit Krylov dimension is kept (at most n = N·nu); 0 asks for the rule ⌈n/8⌉ kept in [15, 20]."""
    assert [krylov_dimension(0, n) for n in (12, 40, 136, 160, 320)] == [12, 15, 17, 20, 20]
    assert krylov_dimension(7, 40) == 7 and krylov_dimension(100, 40) == 40
    ocp = toy_ocp(N)
    assert continuation(ocp, 0, False).krylov_dim == 2 * N  # n = 12 < 15
    assert continuation(ocp, 0, False) is continuation(ocp, 2 * N, False)  # the same compiled update, cached


NOISE = np.array([0.05, 0.05, 0.02, 0.02, 0.02, 0.01])  # σ of the measured (x, y, ψ, u, v, r), as the noise family's


def _noisy(seed: int):
    """ξ ↦ ξ + seeded Gaussian noise on (x, y, ψ, u, v, r) (s and what follows are the controller's own)."""
    rng = np.random.default_rng(seed)

    def measure(xi: np.ndarray) -> np.ndarray:
        noise = np.zeros(len(xi))
        noise[:6] = NOISE * rng.standard_normal(6)
        return np.asarray(xi, float) + noise

    return measure


def test_noisy_measurements_are_corrected_not_reported_as_drift():
    """paper-ws with measurement noise: 24 of 60 C/GMRES steps ended "continuation drift" (0 after the fix).

    A measured state that jumps moves the solution by up to hundreds of N, further than one linearised
    update follows (‖H_ω‖∞ 1e2 … 1e5 after it). The drift was reported, the shifted plan applied, and Newton
    restarted a step later; that restart set the drift rule's scale anew at a guess next to the solution
    (‖∇f‖∞ 5e2 … 1e4 against 3.2e4 at the cold start), so the next update drifted again. Now the update is
    corrected by Newton at the same state (counted: status, iterations) and the scale is the cold start's.
    """
    pb = problem_for("paper-ws")
    cg = run_closed_loop(pb, make_solver("pmp-cgmres"), steps=60, measure=_noisy(2))
    newton = run_closed_loop(pb, make_solver("pmp-newton"), steps=60, measure=_noisy(2))
    rows = cg.rows[:-1]
    failed = [r["status"] for r in rows if not r["success"]]
    assert len(failed) <= 2, failed  # measured 0 (24 before)
    corrected = [r for r in rows if r["status"].startswith("continuation corrected")]
    assert len(corrected) >= 10, len(corrected)  # measured 33: the noise is what a single update cannot follow
    assert all(2 <= r["iterations"] <= 1 + 20 for r in corrected), [r["iterations"] for r in corrected]
    plain = [r["status"] for r in rows[1:] if r["success"] and not r["status"].startswith("continuation corrected")]
    assert set(plain) <= {"continuation step"}, set(plain)
    # the path is followed as well as the converged backend follows it (measured 0.0544 against 0.0533)
    ours, theirs = cg.metrics()["rms_path_error_second_half"], newton.metrics()["rms_path_error_second_half"]
    assert ours <= 1.2 * theirs, (ours, theirs)


def test_corrections_option():
    """0 reports an update past the drift bound as drift, without Newton iterations; negative is refused."""
    pb = problem_for("paper-ws")
    runs = {n: run_closed_loop(pb, make_solver("pmp-cgmres", {"corrections": n}), steps=12, measure=_noisy(2))
            for n in (0, 20)}
    off = [r for r in runs[0].rows[1:-1] if not r["success"]]
    assert off and all(r["status"].startswith("continuation drift") and r["iterations"] == 1 for r in off)
    assert all(r["success"] for r in runs[20].rows[:-1])
    with pytest.raises(ScenarioError) as err:
        make_solver("pmp-cgmres", {"corrections": -1})
    assert err.value.field == "solver.corrections"
