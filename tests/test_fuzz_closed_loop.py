"""Fuzzed closed loops: scenarios drawn in the documented ranges, every default configuration, 30 steps.

Nothing may raise, every step has a status, the applied inputs stay within their bounds
and the run's files are written. The counts per backend and status are printed (-s).
MOMPC_FUZZ_CASES sets the number of cases (default 60, about 3.5 s each on 2 cores: what the suite's
15 minutes leave; bench/test_fuzz.py runs 1000), and
MOMPC_FUZZ_COUNTS a CSV file that receives the counts (label, status, count).
"""

from __future__ import annotations

import csv
import math
import os
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from bench.closed_loop import run_closed_loop, write_run
from problems.build import build_problem
from problems.scenario import parse_scenario
from solvers import configurations

CASES = int(os.environ.get("MOMPC_FUZZ_CASES", "60"))
PARTS = 4  # test functions of CASES / PARTS cases each (_part): the workers' shares of the fuzz even out
STEPS = 30
# Backends that generate and compile code per problem structure (seconds each) would spend the run building.
LABELS = [c.label for c in configurations() if c.backend.build_s < 5.0 and c.backend.compare_steps is None]
COUNTS: Counter = Counter()

PATHS = st.one_of(
    st.builds(lambda a, k: {"type": "sinusoid", "amplitude": a, "wavenumber": k},
              st.floats(0.0, 3.0), st.floats(0.1, 2.0)),
    st.builds(lambda x, y, h: {"type": "line", "origin": [x, y], "heading": h},
              st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi)),
    st.builds(lambda r, cx, cy: {"type": "circle", "radius": r, "center": [cx, cy]},
              st.floats(1.0, 20.0), st.floats(-5, 5), st.floats(-5, 5)),
    st.builds(lambda a: {"type": "figure8", "size": a}, st.floats(1.0, 10.0)),
    st.just({"type": "waypoints", "points": [[0, 0], [2, 1], [4, 0], [6, -1], [8, 0]]}),
)


@st.composite
def scenarios(draw):
    formulation = draw(st.sampled_from(["ws", "lo"]))
    mpc = {"formulation": formulation, "conventions": draw(st.sampled_from(["paper", "authors"])),
           "horizon": draw(st.integers(3, 12))}
    if formulation == "ws":
        mpc["beta"] = draw(st.sampled_from([0.1, 1.0, 10.0]))
    else:
        mpc["epsilon_rel"] = draw(st.sampled_from([0.0, 0.01, 0.1, 1.0]))
    distance, bearing = draw(st.floats(0.0, 10.0)), draw(st.floats(-math.pi, math.pi))
    state = [distance * math.cos(bearing), distance * math.sin(bearing), draw(st.floats(-math.pi, math.pi)),
             draw(st.floats(-1.0, 1.5)), draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5))]
    return {"path": draw(PATHS), "mpc": mpc, "initial": {"state": state, "s": draw(st.floats(-2.0, 5.0))},
            "sim": {"duration": 10.0}}


def _case(tmp_path_factory, spec: dict, which: int) -> None:
    config = configurations([LABELS[which]])[0]
    problem = build_problem(parse_scenario(spec, name="fuzz"))
    # Each case is a new problem structure: compiling it to C (jit) would cost seconds a case and test the
    # compiler, not the algorithm; the same functions run in CasADi's virtual machine instead.
    log = run_closed_loop(problem, config.make({"jit": False} if config.backend.options.has("jit") else {}),
                          steps=STEPS)
    out = tmp_path_factory.mktemp("run")
    summary = write_run(log, out, config.record())
    applied = log.rows[:-1]
    assert applied and all(str(r.get("status", "")) for r in applied)
    U = np.array([[r["Fu"], r["Fv"], r["Fr"], r["vs"]] for r in applied])
    ocp = problem.ocp
    assert np.all(U <= ocp.ubu + 1e-9 * np.maximum(1, abs(ocp.ubu))), U
    assert np.all(U >= ocp.lbu - 1e-9 * np.maximum(1, abs(ocp.lbu))), U
    assert summary["run_status"] != "bound_violation"
    for r in applied:
        COUNTS[(config.label, str(r["status"]).split(":")[0])] += 1
    COUNTS[(config.label, f"run {log.status}")] += 1


def _part(k: int):
    """Part k of the cases: its own seed and xdist group, so that the two workers share the fuzz.

    No shrinking: a failing case is reported as drawn, instead of re-running closed loops for minutes.
    """

    @pytest.mark.long
    @pytest.mark.xdist_group(f"fuzz-closed-loop-{k}")
    @seed(k)
    @settings(max_examples=CASES // PARTS + (k < CASES % PARTS), deadline=None,
              suppress_health_check=list(HealthCheck), phases=(Phase.explicit, Phase.reuse, Phase.generate))
    @given(spec=scenarios(), which=st.integers(0, len(LABELS) - 1))
    def test(tmp_path_factory, spec, which):
        _case(tmp_path_factory, spec, which)

    return test


for _k in range(PARTS):
    globals()[f"test_fuzzed_closed_loops_{_k}"] = _part(_k)


def teardown_module():
    for (label, status), n in sorted(COUNTS.items()):
        print(f"fuzz: {label:<22} {status:<40} {n}")
    if os.environ.get("MOMPC_FUZZ_COUNTS"):
        with open(os.environ["MOMPC_FUZZ_COUNTS"], "w", newline="") as f:
            out = csv.writer(f)
            out.writerow(["label", "status", "count"])
            out.writerows([label, status, n] for (label, status), n in sorted(COUNTS.items()))
