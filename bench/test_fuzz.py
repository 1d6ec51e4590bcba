"""The long fuzz runs: ``MOMPC_FUZZ_LONG=1 pytest bench/test_fuzz.py --benchmark-only -s`` (opt-in: skipped
without the variable, so ``pytest bench --benchmark-only`` stays the solver benchmarks).

The suite runs tests/test_fuzz_results.py with 200 cases and tests/test_fuzz_closed_loop.py
with 100; these run the same tests with 2000 and 1000 cases, each once, in a subprocess (so
hypothesis and the solvers start clean) and time it. The closed-loop run's counts per
configuration and status go into the benchmark's extra_info and are printed; with
``MOMPC_FUZZ_OUT=DIR`` they are also written to ``DIR/fuzz_counts_<which>.csv`` (label, status, count).
Expect about an hour for the closed loops on 2 cores.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LONG = {"results": ("tests/test_fuzz_results.py", "MOMPC_FUZZ_RESULTS", 2000),
        "closed_loop": ("tests/test_fuzz_closed_loop.py", "MOMPC_FUZZ_CASES", 1000)}


def _run(test: str, variable: str, cases: int, counts: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, variable: str(cases), "MOMPC_FUZZ_COUNTS": str(counts)}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", test],
                          cwd=ROOT, env=env, capture_output=True, text=True)


@pytest.mark.skipif(not os.environ.get("MOMPC_FUZZ_LONG"), reason="an hour of fuzzing: set MOMPC_FUZZ_LONG=1")
@pytest.mark.parametrize("which", list(LONG))
def test_long_fuzz(benchmark, tmp_path, which):
    test, variable, cases = LONG[which]
    counts = Path(os.environ.get("MOMPC_FUZZ_OUT", tmp_path)) / f"fuzz_counts_{which}.csv"
    counts.parent.mkdir(parents=True, exist_ok=True)
    counts.unlink(missing_ok=True)
    done = benchmark.pedantic(_run, args=(test, variable, cases, counts), rounds=1, iterations=1)
    benchmark.extra_info["cases"] = cases
    if counts.is_file():
        with counts.open() as f:
            rows = list(csv.DictReader(f))
        benchmark.extra_info["counts"] = {f"{r['label']} | {r['status']}": int(r["count"]) for r in rows}
        for r in rows:
            print(f"fuzz: {r['label']:<22} {r['status']:<40} {r['count']}")
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
