"""The built-in test sets of ``mompc study --test-set NAME``: specs in code, expanded deterministically.

``smoke`` (under a minute on 2 cores): one scenario per kind (nominal WS, LO, an initial offset
with a heading error, a current, a parametric mismatch, measurement noise), 30 steps, IPOPT and
sqp-piqp-rti.

``standard`` (about 15 minutes with the fast backends, bench.study.spec.FAST, on 2 cores): the
families below on the paper's scenario (the sinusoid, WS, N = 10, dt = 0.1 s, paper preset),
200 steps (20 s) per run:

=============  ==========================================================================
family         what varies
=============  ==========================================================================
paths          path type (sinusoid, line, circle, figure8, waypoints) × WS/LO, 0.5 m off
initial        offset 0 / 0.5 / 2 / 5 m × heading error 0 / π/2 / π, at rest
velocity       initial velocity (u, v, r) = (1, 0, 0) and (0.5, 0, 0.2) × offset 0.5 / 2 m
horizon        N = 10 / 20 / 40 × WS/LO
ws-beta        β of (15) = 0.1 / 1 / 10
lo-epsilon     LO with ε_rel = 0.001 / 0.01 / 0.1 and absolute ε = 0.1 / 1
presets        paper / authors conventions × WS/LO
current        constant current 0.1 / 0.3 m/s toward +y (90°, across the path's mean direction)
               and toward −x (180°, against the motion): the plant only
mismatch       every plant coefficient × 0.8 / 1.2 against the model's: the plant only
noise          seeded Gaussian noise on the measured state, σ = NOISE_SIGMA, seeds 1 / 2 / 3
random         40 seeded draws: path type, offset U[0, 3] m, heading error U[−π, π], β logU[0.1, 10]
=============  ==========================================================================

The robustness families (current, mismatch, noise) change the plant only: their scenario files'
``[plant]`` section, which ``mompc simulate`` of those files runs too.
"""

from __future__ import annotations

import math

from problems.errors import ScenarioError

PI = math.pi
# σ of the measured (x, y, ψ, u, v, r): 5 cm, 5 cm, 0.02 rad, 0.02 m/s, 0.02 m/s, 0.01 rad/s.
NOISE_SIGMA = [0.05, 0.05, 0.02, 0.02, 0.02, 0.01]
PATHS = ["sinusoid", "line", "circle", "figure8", "waypoints"]


def _smoke() -> dict:
    return {
        "study": {"name": "smoke", "base": "paper-ws", "solvers": ["ipopt", "sqp-piqp-rti"], "steps": 30,
                  "time_limit_s": 120, "seed": 0},
        "family": [
            {"name": "nominal"},
            {"name": "lo", "set": {"mpc.formulation": "lo"}},
            {"name": "initial", "set": {"path.type": "line", "start.offset": 2.0, "start.heading_error": PI / 2}},
            {"name": "current", "set": {"plant.current": 0.3, "plant.current_direction": 90.0}},
            {"name": "mismatch", "set": {"plant.mismatch": 0.2}},
            {"name": "noise", "set": {"plant.noise": NOISE_SIGMA, "plant.noise_seed": 1}},
        ],
    }


def _standard() -> dict:
    return {
        "study": {"name": "standard", "base": "paper-ws", "steps": 200, "time_limit_s": 600, "seed": 0},
        "family": [
            {"name": "paths", "set": {"start.offset": 0.5},
             "grid": {"path.type": PATHS, "mpc.formulation": ["ws", "lo"]}},
            {"name": "initial", "grid": {"start.offset": [0.0, 0.5, 2.0, 5.0], "start.heading_error": [0.0, PI / 2, PI]}},
            {"name": "velocity", "grid": {"start.velocity": [[1.0, 0.0, 0.0], [0.5, 0.0, 0.2]],
                                          "start.offset": [0.5, 2.0]}},
            {"name": "horizon", "grid": {"mpc.horizon": [10, 20, 40], "mpc.formulation": ["ws", "lo"]}},
            {"name": "ws-beta", "grid": {"mpc.beta": [0.1, 1.0, 10.0]}},
            {"name": "lo-epsilon", "set": {"mpc.formulation": "lo"}, "grid": {"mpc.epsilon_rel": [0.001, 0.01, 0.1]}},
            {"name": "lo-epsilon-abs", "set": {"mpc.formulation": "lo"}, "grid": {"mpc.epsilon": [0.1, 1.0]}},
            {"name": "presets", "grid": {"mpc.conventions": ["paper", "authors"], "mpc.formulation": ["ws", "lo"]}},
            {"name": "current", "grid": {"plant.current": [0.1, 0.3], "plant.current_direction": [90.0, 180.0]}},
            {"name": "mismatch", "grid": {"plant.mismatch": [-0.2, 0.2]}},
            {"name": "noise", "set": {"plant.noise": NOISE_SIGMA}, "grid": {"plant.noise_seed": [1, 2, 3]}},
            {"name": "random", "random": {"draws": 40, "path.type": {"choice": PATHS},
                                          "start.offset": {"uniform": [0.0, 3.0]},
                                          "start.heading_error": {"uniform": [-PI, PI]},
                                          "mpc.beta": {"loguniform": [0.1, 10.0]}}},
        ],
    }


TEST_SETS = {"smoke": _smoke, "standard": _standard}


def builtin_test_set(name: str) -> dict:
    """The spec (a dict, as a parsed TOML file) of a built-in test set."""
    if name not in TEST_SETS:
        raise ScenarioError("--test-set", f"unknown test set {name!r} (built-in: {', '.join(TEST_SETS)})")
    return TEST_SETS[name]()
