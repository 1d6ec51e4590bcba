"""The reports package stays readable: short functions, its template shipped beside it."""

from __future__ import annotations

import ast
from pathlib import Path

REPORTS = Path(__file__).resolve().parents[1] / "reports"
MAX_LINES = 60


def test_no_function_longer_than_60_lines():
    long = []
    for f in REPORTS.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_LINES:
                    long.append(f"{f.relative_to(REPORTS)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long


def test_template_is_package_data():
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("reports", "templates"), autoescape=True)
    html = env.get_template("report.html.j2").render(title="<t>", blocks=[])
    assert "<title>&lt;t&gt;</title>" in html
