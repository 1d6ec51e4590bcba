"""The SQP's compiled pieces against independent dense NumPy formulas: condensing, expansion, the KKT residual.

The condensing and expansion (solvers/sqp/qp/condensing.py) are checked on random QP data, with state
bounds, fixed states (a terminal set), linearised objective-bound rows, a cone and sparse A_k, B_k, H_k, against
the explicit elimination d = T δu + t (T built column by column from unit input steps); the KKT residual
and the active-bound test (solvers/sqp/kkt.py, in the model's evaluation) against their NumPy formulas.
"""

import numpy as np
import pytest

from problems.ocp import Scalarization
from solvers import make_solver
from solvers.sqp.kkt import ACTIVE_GAP, S_MAX, kkt_residual, multiplier_weights
from solvers.sqp.model import Model, SolveData
from solvers.sqp.qp.condensing import Condensing
from solvers.sqp.qp.pattern import QPData, QPStructure
from tests.helpers import problem_for

N, NX, NU = 4, 3, 2
NV, N_W = NX + NU, N * (NX + NU) + NX
CONE = (2, 1)  # (rows per stage, terminal rows)


def _structure(cones: bool, patterns: bool) -> QPStructure:
    iu = [k * NV + NX + i for k in range(N) for i in range(NU)]
    iz = [k * NV + i for k in range(1, N) for i in (0, 2)]  # state bounds on z_1 … z_{N-1}
    fixed = [N * NV + i for i in range(2)]  # two terminal states fixed
    bounded = tuple(sorted(iu + iz + fixed))
    a_pattern = tuple(i for i in range(NX * NX) if i not in (1, 5)) if patterns else None
    b_pattern = tuple(i for i in range(NX * NU) if i != 2) if patterns else None
    # Symmetric Hessian patterns (the Gauss-Newton blocks'): H_k without the (0, 3), (1, 4) pairs, H_N without (0, 2).
    h_pattern = tuple(i * NV + j for i in range(NV) for j in range(NV) if {i, j} not in ({0, 3}, {1, 4})) if patterns else None
    hn_pattern = tuple(i * NX + j for i in range(NX) for j in range(NX) if {i, j} != {0, 2}) if patterns else None
    return QPStructure(N, NX, NU, bounded, bounded, (CONE,) if cones else (), 0 if cones else 2, tuple(fixed),
                       a_pattern, b_pattern, h_pattern, hn_pattern)


def _masked(M: np.ndarray, pattern) -> np.ndarray:
    if pattern is None:
        return M
    mask = np.zeros(M.shape[-2] * M.shape[-1], bool)
    mask[list(pattern)] = True
    return M * mask.reshape(M.shape[-2:])


def _data(s: QPStructure, rng: np.random.Generator) -> QPData:
    lb, ub = np.full(s.n, -np.inf), np.full(s.n, np.inf)
    lb[list(s.finite_lb)] = -rng.random(len(s.finite_lb))
    ub[list(s.finite_ub)] = rng.random(len(s.finite_ub))
    lb[list(s.fixed)] = ub[list(s.fixed)] = 0.25
    # H_k not symmetric: the condensing must read its upper triangle, as the sparse solvers do.
    d = QPData(H=_masked(rng.standard_normal((N, NV, NV)), s.h_pattern), HN=_masked(rng.standard_normal((NX, NX)), s.hn_pattern),
               q=rng.standard_normal(s.n),
               A=_masked(0.7 * rng.standard_normal((N, NX, NX)), s.a_pattern),
               B=_masked(rng.standard_normal((N, NX, NU)), s.b_pattern), b=rng.standard_normal(s.n_eq), lb=lb, ub=ub)
    if s.n_linear:
        d.lin_g, d.lin_h = rng.standard_normal((s.n_linear, s.n)), rng.standard_normal(s.n_linear)
    for nr, nrN in s.cone_sizes:
        d.cone_r.append(rng.standard_normal(N * nr + nrN))
        d.cone_J.append(rng.standard_normal((N, nr, NV)))
        d.cone_JN.append(rng.standard_normal((nrN, NX)))
        d.cone_t.append(1.0)
    return d


def _upper(M: np.ndarray) -> np.ndarray:
    return np.triu(M) + np.triu(M, 1).T


def _dense(s: QPStructure, d: QPData):
    """(T, t, the block-diagonal H read by its upper triangles): d = T δu + t from the dynamics rows."""
    nU = N * NU

    def rollout(du: np.ndarray, b: np.ndarray) -> np.ndarray:
        out, z = np.zeros(s.n), b[:NX].copy()
        for k in range(N):
            out[k * NV : k * NV + NX], out[k * NV + NX : (k + 1) * NV] = z, du[k * NU : (k + 1) * NU]
            z = d.A[k] @ z + d.B[k] @ du[k * NU : (k + 1) * NU] + b[(k + 1) * NX : (k + 2) * NX]
        out[N * NV :] = z
        return out

    T = np.column_stack([rollout(np.eye(nU)[j], np.zeros(s.n_eq)) for j in range(nU)])
    H = np.zeros((s.n, s.n))
    for k in range(N):
        H[k * NV : (k + 1) * NV, k * NV : (k + 1) * NV] = _upper(d.H[k])
    H[N * NV :, N * NV :] = _upper(d.HN)
    return T, rollout(np.zeros(nU), d.b), H, rollout


def _cone_matrix(J: np.ndarray, JN: np.ndarray) -> np.ndarray:
    M = np.zeros((N * J.shape[1] + JN.shape[0], N_W))
    for k in range(N):
        M[k * J.shape[1] : (k + 1) * J.shape[1], k * NV : (k + 1) * NV] = J[k]
    M[N * J.shape[1] :, N * NV :] = JN
    return M


def _close(a: np.ndarray, b: np.ndarray, tol: float = 1e-12) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    fin = np.isfinite(b)
    return a.shape == b.shape and np.array_equal(np.isfinite(a), fin) and bool(
        np.max(np.abs(a[fin] - b[fin]), initial=0.0) <= tol * max(1.0, np.max(np.abs(b[fin]), initial=0.0)))


@pytest.mark.parametrize("cones", [False, True])
@pytest.mark.parametrize("patterns", [False, True])
def test_compiled_condensing_is_the_dense_elimination(cones, patterns):
    """H̄ = Tᵀ H T, q̄ = Tᵀ(q + H t), the state rows S and bounds minus t, the linear rows gᵀT, h − gᵀt and the
    cone rows J T, r + J t: to 1e-12 relative, H exactly symmetric."""
    s = _structure(cones, patterns)
    rng = np.random.default_rng(3)
    cond = Condensing(s)
    for _ in range(3):
        d = _data(s, rng)
        T, t, H, _ = _dense(s, d)
        c = cond.condense(d)
        rows = cond.iz[cond.rows]
        assert cond.n_fixed == len(s.fixed) and set(rows[: cond.n_fixed]) == set(s.fixed)
        assert np.array_equal(c["H"], c["H"].T)
        assert _close(c["H"], T.T @ H @ T)
        assert _close(c["q"], T.T @ (d.q + H @ t))
        assert _close(c["xl"], d.lb[cond.iu]) and _close(c["xu"], d.ub[cond.iu])
        assert _close(c["G"], T[rows]) and _close(c["gl"], d.lb[rows] - t[rows]) and _close(c["gu"], d.ub[rows] - t[rows])
        if s.n_linear:
            assert _close(c["lin_G"], d.lin_g @ T) and _close(c["lin_h"], d.lin_h - d.lin_g @ t)
        for (r_c, J_c), r, J, JN in zip(c["cones"], d.cone_r, d.cone_J, d.cone_JN):
            M = _cone_matrix(J, JN)
            assert _close(J_c, M @ T) and _close(r_c, r + M @ t)
        assert len(c["cones"]) == len(s.cone_sizes)


@pytest.mark.parametrize("cones", [False, True])
def test_compiled_expansion_satisfies_the_sparse_qps_conditions(cones):
    """d = T δu + t; λ_b in place; y makes the Lagrangian stationary in the states: (Eᵀ y + ρ)_z = 0 with
    ρ = H d + q + λ_b + Σ ν (cone or linear rows), E the dynamics rows (d_{z_0} = b_0, d_{z_{k+1}} − A d_z − B d_u)."""
    s = _structure(cones, True)
    rng = np.random.default_rng(5)
    cond = Condensing(s)
    d = _data(s, rng)
    T, t, H, _ = _dense(s, d)
    du, lam_u = rng.standard_normal(N * NU), rng.standard_normal(N * NU)
    lam_rows, nu = rng.standard_normal(len(cond.rows)), rng.random(len(s.cone_sizes) + s.n_linear)
    step, y, lam_b = cond.expand(d, du, lam_u, lam_rows, nu)
    assert _close(step, T @ du + t)
    expect = np.zeros(s.n)
    expect[cond.iu], expect[cond.iz[cond.rows]] = lam_u, lam_rows
    assert np.array_equal(lam_b, expect)
    rho = H @ step + d.q + lam_b
    for j, (r, J, JN) in enumerate(zip(d.cone_r, d.cone_J, d.cone_JN)):
        M = _cone_matrix(J, JN)
        rho += 2.0 * nu[j] * M.T @ (r + M @ step)
    if s.n_linear:
        rho += d.lin_g.T @ nu[len(s.cone_sizes) :]
    E = np.zeros((s.n_eq, s.n))
    E[:NX, :NX] = np.eye(NX)
    for k in range(N):
        r0 = (k + 1) * NX
        E[r0 : r0 + NX, k * NV : k * NV + NX], E[r0 : r0 + NX, k * NV + NX : (k + 1) * NV] = -d.A[k], -d.B[k]
        E[r0 : r0 + NX, (k + 1) * NV : (k + 1) * NV + NX] = np.eye(NX)
    residual = (E.T @ y + rho)[cond.iz]
    assert np.max(np.abs(residual)) <= 1e-12 * max(1.0, np.max(np.abs(rho)))


def _kkt_numpy(model, ev, w, lam, lam_b, nu, c, bounded, delta, scale):
    """The KKT residual as kkt.py computed it in NumPy before it was compiled."""
    lbw, ubw = model.lbw, model.ubw
    s_f, s_b = scale
    c, lam, lam_b, nu = s_f * c, s_f * lam, s_f * lam_b, s_f * nu / s_b
    grad = c @ ev.G + ((nu * s_b) @ ev.G[list(bounded)] if len(bounded) else 0.0) + lam_b
    grad[model.iz] += lam
    grad[model.iz[:-1]] -= np.einsum("kij,ki->kj", ev.A, lam[1:])
    grad[model.iu] -= np.einsum("kij,ki->kj", ev.B, lam[1:])
    Jb = ev.J[list(bounded)] if len(bounded) else np.zeros(0)
    infeas = max(float(np.max(np.abs(ev.g))), float(np.max(s_b * (Jb - delta), initial=0.0)))
    up, lo = np.maximum(lam_b, 0.0), np.maximum(-lam_b, 0.0)
    gap_u = np.where(np.isfinite(ubw), ubw - w, 0.0)
    gap_l = np.where(np.isfinite(lbw), w - lbw, 0.0)
    compl = max(float(np.max(up * gap_u, initial=0.0)), float(np.max(lo * gap_l, initial=0.0)),
                float(np.max(np.abs(nu * s_b * (delta - Jb)), initial=0.0)))
    m = lam.size + len(bounded)
    s_d = max(S_MAX, (np.abs(lam).sum() + np.abs(lam_b).sum() + np.abs(nu).sum()) / (m + model.n)) / S_MAX
    s_c = max(S_MAX, np.abs(lam_b).sum() / model.n) / S_MAX
    return max(float(np.max(np.abs(grad))) / s_d, infeas, compl / s_c)


def _active_numpy(model, w, lam_b):
    lb, ub = model.lbw - w, model.ubw - w
    tol = ACTIVE_GAP * np.maximum(1.0, np.abs(np.where(np.isfinite(model.lbw), model.lbw, 0.0)))
    tol_u = ACTIVE_GAP * np.maximum(1.0, np.abs(np.where(np.isfinite(model.ubw), model.ubw, 0.0)))
    fixed = model.lbw == model.ubw
    at_lb = np.isfinite(lb) & (-lb <= tol) & ((lam_b <= 0.0) | fixed)
    at_ub = np.isfinite(ub) & (ub <= tol_u) & ((lam_b >= 0.0) | fixed) & ~at_lb
    centre = np.where(at_lb, np.where(np.isfinite(lb), lb, 0.0), np.where(at_ub, np.where(np.isfinite(ub), ub, 0.0), 0.0))
    return at_lb | at_ub, centre


@pytest.fixture(scope="module")
def terminal_model():
    """paper-ws-terminal's model (state bounds, a terminal set z_N = z̄) and its start."""
    pb = problem_for("paper-ws-terminal")
    z0, P, cold = pb.start()
    return Model(pb.ocp, (), True), z0, P, cold


def test_compiled_kkt_residual_and_active_bounds_are_the_numpy_formulas(terminal_model):
    """At random iterates, some on their bounds: the residual to 1e-13 relative, the active set and its centre exactly."""
    model, z0, P, cold = terminal_model
    rng = np.random.default_rng(11)
    c, bounded, delta = np.array([0.3, 0.7]), (0,), np.array([5.0])
    data = SolveData(model, z0, P, c, bounded, delta)
    n_active = 0
    for trial in range(4):
        w = rng.standard_normal(model.n) * 3.0
        w[: model.nx] = z0
        pick = rng.random(model.n) < 0.3  # onto a bound, within ACTIVE_GAP or on it
        w = np.where(pick & np.isfinite(model.lbw), model.lbw + 1e-9 * rng.random(model.n), w)
        w = np.clip(w, model.lbw, model.ubw)
        lam, lam_b = rng.standard_normal((model.N + 1, model.nx)), rng.standard_normal(model.n)
        nu, scale = np.array([0.4 + trial]), (0.5, np.array([0.8]))
        ev = model.evaluate(w, z0, P, lam, c, np.zeros(2), lam_b, multiplier_weights(c, bounded, nu))
        ref = _kkt_numpy(model, ev, w, lam, lam_b, nu, c, bounded, delta, scale)
        assert abs(kkt_residual(data, ev, nu, scale) - ref) <= 1e-13 * ref
        active, centre = _active_numpy(model, w, lam_b)
        assert np.array_equal(ev.active, active) and np.array_equal(ev.centre, centre)
        n_active += int(active.sum())
    assert n_active > 4 * len(model.lbw[model.lbw == model.ubw])  # more than the fixed ones: the test bites


def test_non_finite_derivatives_fail_the_evaluation(terminal_model):
    """A NaN anywhere in w reaches ∇J and H: the evaluation says so (a NaN residual too)."""
    model, z0, P, cold = terminal_model
    w = np.zeros(model.n)
    w[: model.nx] = z0
    lam, lam_b, c = np.zeros((model.N + 1, model.nx)), np.zeros(model.n), np.array([0.3, 0.7])
    assert model.evaluate(w, z0, P, lam, c, np.zeros(2), lam_b, c).finite
    w[model.nx + 3] = np.nan
    ev = model.evaluate(w, z0, P, lam, c, np.zeros(2), lam_b, c)
    assert not ev.finite
    assert np.isnan(kkt_residual(SolveData(model, z0, P, c, (), np.zeros(0)), ev, np.zeros(0), (1.0, np.zeros(0))))


def test_compiled_and_vm_condensing_agree_in_a_solve():
    """jit (compiled C) and CasADi's VM: one solve of paper-ws, the same steps to rounding.

    At N = 4: compiling N = 10's functions on an empty cache took 105 s of the suite's time, and the
    generated code is the same per stage."""
    pb = problem_for("paper-ws", horizon=4)
    z0, P, cold = pb.start()
    a = pb.logistic_alpha(z0[:7])
    runs = [make_solver("sqp-piqp", {"jit": jit}).solve(pb.ocp, z0, P, Scalarization((a, 1 - a)), cold)
            for jit in (False, True)]
    assert all(r.success for r in runs) and runs[0].iterations == runs[1].iterations
    np.testing.assert_allclose(runs[1].U, runs[0].U, rtol=0, atol=1e-9)
