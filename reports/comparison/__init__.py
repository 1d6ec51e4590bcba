"""The comparison report: result files in, DIR/index.html (self-contained) and DIR/README.md out.

* :mod:`reports.comparison.data`   -- :func:`load_results` (every result file, through :mod:`reports.read`);
* :mod:`reports.comparison.tables` -- the DataFrames (closed loops, single solves, benchmarks, Theorem 1, scaling);
* :mod:`reports.comparison.notes`  -- the sentences whose facts come from the files (reference, tolerances);
* :mod:`reports.comparison.page`   -- :func:`write_report`: the jinja2 page and the Markdown twin.

Entry points: ``load_results(paths)`` and ``write_report(results, out)``. This package reads
result files only; it imports nothing from ``problems``, ``solvers`` or ``bench``.
"""

from reports.comparison.data import Results, load_results
from reports.comparison.page import write_report
from reports.comparison.tables import (
    SHIFT_S, benchmark_table, closed_loop_table, headline_table, shifted_geometric_mean, solve_table, theorem1_table,
)
from reports.read import ResultFileError
from reports.render import format_cell

__all__ = ["Results", "ResultFileError", "SHIFT_S", "benchmark_table", "closed_loop_table", "format_cell",
           "headline_table", "load_results", "shifted_geometric_mean", "solve_table", "theorem1_table",
           "write_report"]
