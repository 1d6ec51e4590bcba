"""Test-session settings: one BLAS/OpenMP thread, as the study's workers use; the order of the work.

The suite runs in one process on 2 cores beside the subprocesses some tests start (study
workers, compilers); BLAS threads spinning against them cost time and change nothing else.

Scheduling (``--dist loadgroup --no-loadscope-reorder``, pyproject's addopts): every test file is
one xdist group, as with ``--dist loadfile`` (its module fixtures, compiled once, stay on one
worker), except tests that name a group of their own (the fuzz tests' parts). Groups holding a
test marked ``long`` run first: a minutes-long test scheduled last keeps one worker busy while
the other idles (CI took 14 min with both fuzz tests last, one worker busy for 10 min of CPU, the other 5).
"""

import os

import pytest

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
    items.sort(key=lambda item: item.get_closest_marker("long") is None)  # stable: file order otherwise
