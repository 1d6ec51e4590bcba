"""Theorem 1 on the paper's WS scenario and a circle, for IPOPT and every backend that reports ν.

Case 1 (J1 ≤ δ active) and Case 2 (inactive, ν = α = 0) at ε from the span of J1
between the minimisers of J1 and J2 (bench.theorem1.proof_epsilons, with IPOPT, so every
backend solves the same problems); ε = 0 (no constraint qualification) is reported.
Every backend runs at tol 1e-10 where it has that option; the PMP backends also at
γ = 1e-8, so that their log-barrier problem approximates the exact one (at the paper's
γ = 1e-4 the residual of the exact problem at their LO point is about √γ on weakly
active bounds: 8e-4 measured). Tolerances: 1e-6 relative; 1e-4 for the barrier backends
(pmp-*). sqp-cvxpy-osqp is not checked: OSQP (ADMM) does not reach the accuracy the SQP
needs on these subproblems and fails LO stage 1 (its iteration limit, measured), so
there is no LO point to check the theorem at.
"""

from functools import lru_cache

import numpy as np
import pytest

from bench.serialize import dumps
from bench.theorem1 import format_case, format_spread, nu_spread, proof_epsilons, theorem1_case
from problems.errors import ScenarioError
from solvers import backends, make_solver
from tests.helpers import problem_for

TIGHT = {"tol": 1e-10}
BIASED = {"pmp-newton", "pmp-cgmres"}  # log-barrier bias: 1e-4 relative
UNCHECKED = {"sqp-cvxpy-osqp"}  # fails LO stage 1 (see the module docstring)
BARRIER = {"gamma": 1e-8}
SCENARIOS = ["paper-ws", "circle-ws"]
OTHERS = [n for n, b in backends().items()
          if b.availability() is None and not b.closed_loop_only and b.compare_steps is None
          and n != "ipopt" and n not in UNCHECKED]  # control-optimal (seconds per solve, no ν) is left out


def rtol(backend: str) -> float:
    return 1e-4 if backend in BIASED else 1e-6


@lru_cache(maxsize=None)
def problem(name: str):
    return problem_for(name)


@lru_cache(maxsize=None)
def epsilons(name: str) -> tuple[float, ...]:
    return tuple(proof_epsilons(problem(name), make_solver("ipopt", TIGHT)))


@lru_cache(maxsize=None)
def solver(backend: str):
    """The backend at a tight tolerance where it has a ``tol`` option, else at its defaults."""
    options = {**TIGHT, **(BARRIER if backend in BIASED else {})}
    try:
        return make_solver(backend, options)
    except ScenarioError:
        return make_solver(backend)


@lru_cache(maxsize=None)
def case(backend: str, name: str, which: int) -> dict:
    """which: 0 = ε = 0, 1 = Case 1, 2 = Case 2."""
    return theorem1_case(problem(name), solver(backend), epsilons(name)[which])


def check_case1(c: dict, tol: float) -> None:
    assert c["lo_success"] and c["active"] and c["nu"] > 0, format_case(c)
    assert c["alpha"] == pytest.approx(c["nu"] / (1 + c["nu"]))
    assert c["kkt_ws_at_lo"] <= tol, format_case(c)
    w = c["warm"]
    assert w["success"] and w["rel_dU"] <= tol, format_case(c)
    assert w["dJ1"] <= tol * abs(c["J1"]) and w["dJ2"] <= tol * abs(c["J2"])


def check_case2(c: dict, tol: float, nu_tol: float) -> None:
    assert c["lo_success"] and not c["active"], format_case(c)
    assert c["J1"] < c["delta"]
    assert abs(c["nu"]) <= nu_tol and abs(c["alpha"]) <= nu_tol, format_case(c)
    assert c["kkt_ws_at_lo"] <= tol and c["warm"]["success"] and c["warm"]["rel_dU"] <= tol, format_case(c)


@pytest.mark.parametrize("name", SCENARIOS)
def test_ipopt_case1_active(name):
    c = case("ipopt", name, 1)
    check_case1(c, 1e-6)
    assert c["nu_source"] == "solver"
    # The solver's ν against the one estimated from the problem alone (bench.kkt).
    assert c["nu_problem"] == pytest.approx(c["nu"], rel=1e-6)
    assert c["cold"]["success"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_ipopt_case2_inactive(name):
    c = case("ipopt", name, 2)
    check_case2(c, 1e-6, nu_tol=1e-8)


@pytest.mark.parametrize("name", ["paper-ws"])
def test_epsilon_zero_is_reported_for_every_backend(name):
    """No constraint qualification at ε = 0: an outcome per backend, never an exception."""
    for backend in ["ipopt", *OTHERS]:
        c = case(backend, name, 0)
        assert c["cq_fails"] and c["epsilon"] == 0.0
        assert isinstance(format_case(c), str)
        dumps(c)  # JSON-able
        assert all(isinstance(s, str) for s in c["lo_status"])
    # What IPOPT does there, measured: it converges, with ν far above Case 1's (ν → ∞ as ε → 0).
    c0, c1 = case("ipopt", name, 0), case("ipopt", name, 1)
    assert c0["lo_success"] and c0["nu"] > 100 * c1["nu"], format_case(c0)


@pytest.mark.parametrize("backend", OTHERS or [pytest.param("-", marks=pytest.mark.skip(reason="no other backend here"))])
@pytest.mark.parametrize("name", SCENARIOS)
def test_backend_theorem1(backend, name, request):
    if backend == "acados-sqp":
        # Measured on this project's machine (where acados runs beside CasADi's hpipm): at tol 1e-10 the
        # inactive case's LO stage 2 ends at max_iter (paper-ws, ε = 4.2e5) and the circle's active case
        # has kkt_ws@lo = 4.0e-5 > 1e-6; the cause is not known yet (acados' residuals are unscaled).
        request.applymarker(pytest.mark.xfail(reason="acados-sqp: Theorem 1 at tol 1e-10 not reached (see above)",
                                              strict=False))
    c1 = case(backend, name, 1)
    if any(str(s).startswith("unavailable: process conflict") for s in c1["lo_status"]):
        # acados refuses to load beside another libhpipm already in this process (its record's
        # process_conflicts); tests/test_acados.py checks its ν against IPOPT's in processes of its own.
        pytest.skip(f"{backend}: {c1['lo_status'][0]}")
    if c1["lo_success"] and c1["nu_solver"] is None:
        pytest.skip(f"{backend} reports no ν")
    tol = rtol(backend)
    check_case1(c1, tol)
    assert c1["nu"] == pytest.approx(case("ipopt", name, 1)["nu"], rel=tol)
    check_case2(case(backend, name, 2), tol, nu_tol=tol)


@pytest.mark.parametrize("name", SCENARIOS)
def test_nu_agrees_across_backends(name):
    cases = [case(b, name, 1) for b in ["ipopt", *OTHERS]]
    (row,) = nu_spread(cases)
    reporting = [b for b, o in row["outcome"].items() if o == "ok"]
    assert "ipopt" in reporting
    assert row["nu_rel_spread"] <= max(rtol(b) for b in reporting), format_spread([row])


def test_nu_spread_marks_failures_and_missing_nu():
    base = {"epsilon": 1.0, "lo_success": True}
    cases = [
        {**base, "backend": "a", "nu_solver": 2.0}, {**base, "backend": "b", "nu_solver": 2.002},
        {**base, "backend": "c", "nu_solver": None}, {**base, "backend": "d", "lo_success": False, "nu_solver": None},
        {**base, "epsilon": 9.0, "backend": "a", "nu_solver": 0.0},
    ]
    rows = nu_spread(cases)
    assert rows[0]["outcome"] == {"a": "ok", "b": "ok", "c": "no nu", "d": "failed"}
    assert rows[0]["nu_rel_spread"] == pytest.approx(0.002 / 2.002)
    assert rows[1]["nu_rel_spread"] is None and rows[1]["nu_abs_spread"] == 0.0  # Case 2: all zero
    assert "no nu" in format_spread(rows)


class _DropNu:
    """IPOPT with its ν withheld: the case falls back to ν estimated from the problem."""

    name = "ipopt-without-nu"

    def __init__(self):
        self.inner = make_solver("ipopt", TIGHT)

    def solve(self, *args):
        r = self.inner.solve(*args)
        r.nu = np.array([])
        return r


class _Raises:
    name = "raises"

    def solve(self, *args):
        raise RuntimeError("boom")


def test_backend_without_nu_uses_the_problem_estimate():
    c = theorem1_case(problem("paper-ws"), _DropNu(), epsilons("paper-ws")[1])
    assert c["nu_solver"] is None and c["nu_source"] == "problem"
    assert c["nu"] == pytest.approx(case("ipopt", "paper-ws", 1)["nu"], rel=1e-6)
    assert c["warm"]["rel_dU"] <= 1e-6
    assert nu_spread([c])[0]["outcome"] == {"ipopt-without-nu": "no nu"}


def test_a_raising_backend_is_a_reported_failure():
    c = theorem1_case(problem("paper-ws"), _Raises(), 1.0)
    assert c["failure"] == "stage 1 failed" and not c["lo_success"]
    assert c["lo_status"] == ["error: RuntimeError: boom"]
    assert "FAILED" in format_case(c)
    dumps(c)
