"""The C/GMRES update's own checks (solvers.pmp.cgmres_step.CHECKS) against the solver's numeric ones.

The compiled update returns whether its data are finite, whether its guess and its result are
strictly inside the bounds, and the bound multipliers at u⁺, so that the solver does not compute
them again in Python on every closed-loop step: they must agree with InputBounds, StateBounds and
the finiteness test they replace, to the digit, and the solver must answer as it did before
(non-finite data: a failure that leaves the continuation's memory as it was; a guess on a bound:
pushed inside first).
"""

from __future__ import annotations

import numpy as np
import pytest

from problems.ocp import OCP, Guess, Scalarization
from solvers import make_solver
from solvers.pmp import cgmres_step
from solvers.pmp.cgmres import Continuation, Update
from solvers.pmp.functions import Functions
from solvers.pmp.states import StateBounds
from tests.helpers import toy_ocp

N = 6
GAMMA = 1e-3



def _data():
    return np.array([0.4, -0.2]), np.linspace(0.0, 0.5, N + 1)[None, :], np.array([0.7, 0.3])


def _guesses() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(5)
    inside = np.vstack([rng.uniform(-0.9, 0.9, N), rng.uniform(-1.5, 0.7, N)])
    out = {"inside": inside, "zero": np.zeros((2, N))}
    for name, (i, j, v) in {"on the upper bound": (0, 1, 1.0), "beyond the lower bound": (0, 2, -1.5),
                            "nan": (1, 3, np.nan), "+inf": (1, 0, np.inf), "-inf (no lower bound)": (1, 4, -np.inf),
                            "far (states outside)": (0, 0, 0.99)}.items():
        U = inside.copy()
        U[i, j] = v
        if name.startswith("far"):
            U[0] = 0.99
        out[name] = U
    return out


@pytest.mark.parametrize("state_bounds", [False, True])
def test_compiled_checks_are_the_numeric_checks(state_bounds):
    ocp = toy_ocp(N, state_bounds)
    fun, update = Functions(ocp, ()), Continuation(ocp, 5, jit=False)
    x0, P, c = _data()
    rng = np.random.default_rng(7)
    F_prev, D = 1e-2 * rng.normal(size=2 * N), rng.uniform(0.05, 2.0, 2 * N)
    mu = np.where(StateBounds(ocp).eq.T, 0.3, 0.0)
    seen = set()
    for name, U in _guesses().items():
        for bad in (None, "x0", "P", "c"):
            data = {"x0": x0.copy(), "P": P.copy(), "c": c.copy()}
            if bad is not None:
                data[bad].flat[0] = np.nan
            r = update(U, data["x0"], data["P"], data["c"], F_prev, D, GAMMA, 0.6, 1e-6, mu, 10.0)
            finite_data = all(np.isfinite(a).all() for a in (U, *data.values()))
            assert r.data_finite == finite_data, (name, bad)
            assert r.guess_inside == fun.strictly_inside(U), name
            finite = bool(np.isfinite(r.Phi) and np.isfinite(r.F).all() and np.isfinite(r.Z).all())
            assert r.finite == finite, (name, bad)
            assert r.inside == fun.strictly_inside(r.U), (name, bad)
            assert r.states_inside == fun.states.inside(r.Z), (name, bad)
            assert r.lam_u.tobytes() == fun.bound_multipliers(r.U, GAMMA).tobytes(), (name, bad)
            assert r.stationarity == np.max(np.abs(r.F)) or not finite
            seen.add((r.data_finite, r.guess_inside, r.finite, r.inside, r.states_inside))
    # each flag seen either way
    assert all(len({flags[i] for flags in seen}) == 2 for i in range(5 if state_bounds else 4)), seen


def test_state_multipliers_without_state_bounds_are_zero():
    states = StateBounds(toy_ocp(N, False))
    Z = np.random.default_rng(1).normal(size=(2, N + 1))
    lam = states.multipliers(Z, GAMMA, np.ones((2, N)))
    assert lam.shape == (N + 1, 2) and not lam.any()


def _warm(solver, ocp: OCP) -> Guess:
    """A cold solve, one update: the shifted guess of the update (the next call updates again)."""
    x0, P, c = _data()
    scal = Scalarization(tuple(c))
    cold = solver.solve(ocp, x0, P.T, scal, Guess(np.zeros((N + 1, 2)), np.zeros((N, 2))))
    first = solver.solve(ocp, x0, P.T, scal, cold.as_guess().shifted())
    assert cold.success and first.status == "continuation step", (cold.status, first.status)
    return first.as_guess().shifted()


FIELDS = ("Z", "U", "J", "lam_dyn", "lam_u", "lam_z")


def _same(a, b) -> bool:
    return a.status == b.status and all(getattr(a, f).tobytes() == getattr(b, f).tobytes() for f in FIELDS)


@pytest.mark.parametrize("bad", ["x0", "P", "weights", "guess nan", "guess inf"])
def test_non_finite_data_fail_and_leave_the_continuation_as_it_was(bad):
    ocp = toy_ocp(N, False)
    x0, P, c = _data()
    a, b = (make_solver("pmp-cgmres", {"jit": False}) for _ in range(2))
    guess, guess_b = _warm(a, ocp), _warm(b, ocp)
    args = {"x0": x0.copy(), "P": P.T.copy(), "weights": c.copy(), "U": guess.U.copy()}
    if bad.startswith("guess"):
        args["U"][2, 1] = np.nan if bad == "guess nan" else np.inf  # inf: push_inside would have moved it inside
    else:
        args[bad].flat[0] = np.inf
    failed = a.solve(ocp, args["x0"], args["P"], Scalarization(tuple(args["weights"])),
                     Guess(guess.Z, args["U"], guess.lam_dyn, guess.lam_u, guess.lam_z, guess.nu))
    assert not failed.success and failed.status == "invalid input: non-finite data"
    # the next step as if the failed call had not been made
    after_a = a.solve(ocp, x0, P.T, Scalarization(tuple(c)), guess)
    after_b = b.solve(ocp, x0, P.T, Scalarization(tuple(c)), guess_b)
    assert after_a.status.startswith("continuation") and _same(after_a, after_b)


def test_a_guess_on_a_bound_is_pushed_inside_before_the_update():
    ocp = toy_ocp(N, False)
    x0, P, c = _data()
    a, b = (make_solver("pmp-cgmres", {"jit": False}) for _ in range(2))
    guess, _ = _warm(a, ocp), _warm(b, ocp)
    U = guess.U.copy()
    U[1, 0], U[3, 0] = 1.0, -1.0  # on the upper, on the lower bound
    pushed = Functions(ocp, ()).push_inside(U.T).T

    def with_U(V: np.ndarray) -> Guess:
        return Guess(guess.Z, V, guess.lam_dyn, guess.lam_u, guess.lam_z, guess.nu)

    ra = a.solve(ocp, x0, P.T, Scalarization(tuple(c)), with_U(U))
    rb = b.solve(ocp, x0, P.T, Scalarization(tuple(c)), with_U(pushed))
    assert ra.status.startswith("continuation") and _same(ra, rb)


def test_update_fields_end_with_the_checks_in_their_order():
    assert Update._fields[-len(cgmres_step.CHECKS):] == cgmres_step.CHECKS
    assert cgmres_step.OUTPUTS[-1] == "checks"
