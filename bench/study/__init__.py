"""Solver-selection studies: test sets of MOMPC scenarios, a resumable runner (local pool or Dask), a store.

* :mod:`bench.study.spec`     -- the spec format, its expansion into scenarios and runs, run keys;
* :mod:`bench.study.testsets` -- the built-in test sets (``smoke``, ``standard``);
* :mod:`bench.study.worker`   -- one run in a worker: cached problems, the closed loop, the row;
* :mod:`bench.study.engines`  -- in-process, local process pool, Dask;
* :mod:`bench.study.store`    -- DIR/study.sqlite (WAL, table ``runs``), trajectories, scenario files;
* :mod:`bench.study.runner`   -- :func:`run_study`, the one code path of ``mompc study`` and ``mompc compare``;
* :mod:`bench.study.command`  -- the ``mompc study`` command.

The report is reports/study.py (it reads the store's files only).
"""

from bench.study.runner import StudyOutcome, run_study
from bench.study.spec import RunSpec, ScenarioPoint, StudySpec, load_spec, parse_spec
from bench.study.testsets import TEST_SETS, builtin_test_set

__all__ = ["RunSpec", "ScenarioPoint", "StudyOutcome", "StudySpec", "TEST_SETS", "load_spec", "parse_spec",
           "run_study", "builtin_test_set"]
