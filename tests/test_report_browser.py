"""The report in a real browser: headless Chromium opens index.html from disk.

Skipped, with the reason, where Chromium or Playwright is absent; `.ci/run` installs
Debian's chromium so that it runs in CI.
"""

import shutil

import pytest

from reports.comparison import load_results, write_report
from tests.report_fixtures import write_results

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (Debian: apt-get install chromium)")

# Without the background-networking flags Chromium tries to reach Google's hosts, which a
# closed network refuses; --no-sandbox because CI runs as root.
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-quic"]


def test_report_renders_in_chromium(tmp_path):
    out = tmp_path / "report"
    write_report(load_results([write_results(tmp_path / "in")]), out)
    problems = []
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
            page.goto((out / "index.html").as_uri(), wait_until="load")
            images = page.evaluate("Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth])")
            cells = page.evaluate("Array.from(document.querySelectorAll('table')).map(t => t.querySelectorAll('tbody td').length)")
            page.screenshot(path=str(out / "screenshot.png"), full_page=True)
        finally:
            browser.close()
    assert not problems, problems
    assert len(images) >= 6
    broken = [alt for alt, complete, width in images if not complete or width == 0]
    assert not broken, f"images that did not load: {broken}"
    assert cells and min(cells) > 0, f"an empty table: cells per table {cells}"
    assert (out / "screenshot.png").stat().st_size > 20_000
