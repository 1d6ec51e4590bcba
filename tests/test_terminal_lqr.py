"""The LQR terminal ingredients from python-control (problems/terminal.py, terminal = "lqr")."""

import numpy as np
import pytest

from problems.error_dynamics import NE
from problems.scenario import load_builtin
from problems.terminal import dare_residual, largest_level, linearise_error_dynamics, lqr_terminal
from tests.helpers import problem_for

RNG = np.random.default_rng(11)


@pytest.fixture(scope="module", params=["paper-lo-terminal", "paper-ws-terminal", "authors-lo-section5"])
def lqr(request):
    return lqr_terminal(load_builtin(request.param))


def test_P_solves_the_dare(lqr):
    assert dare_residual(lqr.A, lqr.B, lqr.Q, lqr.R, lqr.S, lqr.P) < 1e-9
    assert np.all(np.linalg.eigvalsh(lqr.P) > 0)
    # K is the DARE's gain: (R + BᵀPB)⁻¹(BᵀPA + Sᵀ).
    K = np.linalg.solve(lqr.R + lqr.B.T @ lqr.P @ lqr.B, lqr.B.T @ lqr.P @ lqr.A + lqr.S.T)
    np.testing.assert_allclose(lqr.K, K, rtol=1e-8, atol=1e-8 * np.max(np.abs(K)))
    assert np.max(np.abs(np.linalg.eigvals(lqr.A - lqr.B @ lqr.K))) < 1


def _on_or_in(lqr, n):
    """Samples of {ξ̃ᵀPξ̃ ≤ c}: half on the boundary, half inside."""
    d = RNG.normal(size=(n, NE))
    scale = np.sqrt(lqr.c / np.einsum("ij,jk,ik->i", d, lqr.P, d))
    return d * (scale * np.where(np.arange(n) % 2 == 0, 1.0, RNG.uniform(0, 1, n)))[:, None]


def test_terminal_set_is_invariant_under_the_lqr_law_and_keeps_the_inputs_within_bounds(lqr):
    Acl = lqr.A - lqr.B @ lqr.K
    for e in _on_or_in(lqr, 2000):
        assert lqr.level(e) <= lqr.c * (1 + 1e-9)
        u = lqr.kappa(e)
        assert np.all(u <= lqr.ub + 1e-9) and np.all(u >= lqr.lb - 1e-9)
        e_next = Acl @ e
        assert lqr.level(e_next) <= lqr.level(e) * (1 + 1e-12)  # V decreases, so the set is invariant
        # The decrease condition (26)/(29) for the linearisation: V(ξ̃⁺) − V(ξ̃) + L(ξ̃, κ) ≤ 0.
        du = -lqr.K @ e
        L = e @ lqr.Q @ e + 2 * e @ lqr.S @ du + du @ lqr.R @ du
        assert lqr.level(e_next) - lqr.level(e) + L <= 1e-9 * max(1.0, lqr.level(e))


def test_the_level_is_the_largest_admissible(lqr):
    # On the boundary some input reaches its bound: the maximiser of k_iᵀξ̃ over the ellipsoid.
    P_inv = np.linalg.inv(lqr.P)
    reach = [np.sqrt(lqr.c * k @ P_inv @ k) for k in lqr.K]
    margin = np.minimum(lqr.ub - lqr.u_ff, lqr.u_ff - lqr.lb)
    assert np.min(margin - np.array(reach)) == pytest.approx(0.0, abs=1e-9 * np.max(margin))
    assert largest_level(lqr.K, lqr.P, lqr.ub, lqr.lb, lqr.ub) == 0.0  # on a bound: no admissible level


def test_linearisation_is_at_the_reference_speed_on_the_manifold():
    sc = load_builtin("paper-lo-terminal")
    lin = linearise_error_dynamics(sc, 1.0)
    assert lin["sdot"] == pytest.approx(1 / np.sqrt(1 + np.cos(1.0) ** 2))
    assert np.max(np.abs(lin["tau0"])) < 1e-12  # the feed-forward (37) holds the manifold in continuous time


def test_lqr_terminal_in_the_ocp():
    pb = problem_for("paper-lo-terminal", terminal="lqr")
    ocp, lqr = pb.ocp, pb.lqr
    assert ocp.n_terminal_inequality == 1 and ocp.lbx_N is None
    z = np.zeros(8)
    z[:NE] = _on_or_in(lqr, 2)[0]
    assert float(ocp.terminal_inequality(z, [0, 0])) == pytest.approx(0.0, abs=1e-9)
    # J1's terminal term is ξ̃ᵀPξ̃ (0..N-1: P alone).
    r = np.asarray(ocp.objectives[0].terminal_residual(z, [0, 0])).ravel()
    assert np.dot(ocp.objectives[0].terminal_weight * r, r) == pytest.approx(lqr.level(z[:NE]), rel=1e-10)
    # κ at the linearisation point (s*, ṡ_r(s*)) is the LQR law, s̈ = 0.
    z[6], z[7] = lqr.s, lqr.sdot
    np.testing.assert_allclose(pb.kappa(z), np.concatenate([lqr.kappa(z[:NE]), [0.0]]), rtol=1e-12, atol=1e-9)
    assert problem_for("paper-lo-terminal").ocp.terminal_inequality is None
