"""Result files are untrusted input: hypothesis-generated ones never give a traceback or a file outside --out.

MOMPC_FUZZ_RESULTS sets the number of cases (default 200; bench/test_fuzz.py runs 2000).
Each case writes a small result tree (a closed-loop run directory, a scaling table, a
summary), with fields replaced by wrong types, cut short, named to escape, NaN or huge,
and runs `mompc report` on it: the exit code is 0 or 2, an error is one line naming
the file, and nothing appears outside the output directory. In half the cases the damaged
run directories get a fresh manifest afterwards (as a forger would write), so that the damage
reaches the typed readers instead of stopping at the manifest's hashes.
"""

from __future__ import annotations

import csv
import json
import os
import re
from collections import Counter

import pytest
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from bench.cli import main
from tests.report_fixtures import seal, write_results

CASES = int(os.environ.get("MOMPC_FUZZ_RESULTS", "200"))
PARTS = 4  # test functions of CASES / PARTS cases each (_part): the workers' shares of the fuzz even out
OUTCOMES: Counter = Counter()  # exit 0, or exit 2 with the file the error names
NASTY = st.one_of(st.none(), st.booleans(), st.integers(-10**18, 10**18), st.floats(allow_nan=True),
                  st.text(max_size=12), st.just("x/../../../../../../tmp/mompc_escape"), st.just("nan"),
                  st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))
FILES = ("run.json", "summary.json", "trajectory.csv", "path.csv", "manifest.json", "scaling.csv", "solves.csv",
         "bench.json")


@st.composite
def damage(draw):
    """(file, how, key or cut, value): what to do to one file of the synthetic results."""
    file = draw(st.sampled_from(FILES))
    how = draw(st.sampled_from(["replace_key", "truncate", "whole", "cell"]))
    return file, how, draw(st.text(min_size=1, max_size=15)), draw(NASTY), draw(st.integers(0, 400))


def _apply(root, file, how, key, value, cut):
    path = next(p for p in sorted(root.rglob(file)))
    text = path.read_text()
    if how == "truncate":
        path.write_text(text[: cut % max(1, len(text))])
    elif how == "whole":
        path.write_text(json.dumps(value) if file.endswith(".json") else str(value))
    elif file.endswith(".json"):
        try:
            data = json.loads(text)
        except ValueError:  # already damaged by an earlier hit
            return
        if isinstance(data, dict):
            target = key if how == "replace_key" else next(iter(data), key)
            data[target if how == "cell" else next(iter(sorted(data)), key)] = value
        path.write_text(json.dumps(data))
    else:
        lines = text.splitlines()
        if len(lines) > 1:
            cells = lines[1].split(",")
            cells[cut % len(cells)] = str(value).replace(",", ";").replace("\n", " ")
            lines[1] = ",".join(cells)
        path.write_text("\n".join(lines) + "\n")


@pytest.fixture(autouse=True)
def _coarse_figures(monkeypatch):
    """PNGs at 20 dpi: every plotting call still runs on the damaged data, at a fraction of the pixels
    (a fully rendered report cost about 7 s at the reports' 110-120 dpi, 41 of the 200 cases)."""
    from matplotlib.figure import Figure

    savefig = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda self, *args, **kw: savefig(self, *args, **{**kw, "dpi": 20}))


def _case(tmp_path_factory, capsys, hits: list, reseal: bool) -> None:
    base = tmp_path_factory.mktemp("case")
    root = write_results(base / "results")
    for hit in hits:
        _apply(root, *hit)
    if reseal:
        for manifest in root.rglob("manifest.json"):
            if (manifest.parent / "run.json").is_file():
                seal(manifest.parent)
    out = base / "out"
    before = set(p for p in base.parent.iterdir())
    rc = main(["report", str(root), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc in (0, 2), err
    if rc == 2:
        assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
        named = re.search(r"([\w.-]+\.(?:csv|json|jsonl)): ", err)
        OUTCOMES[f"exit 2: {named.group(1) if named else 'other'}"] += 1
    else:
        OUTCOMES["exit 0"] += 1
    assert set(p for p in base.parent.iterdir()) == before  # nothing beside the case's own folder
    assert not os.path.exists("/tmp/mompc_escape.png") and not os.path.exists("/tmp/mompc_escape")


def _part(k: int):
    """Part k of the cases: its own seed and xdist group, so that the two workers share the fuzz.

    No shrinking: a failure is reported as drawn (with its reproduce_failure blob) instead of
    spending five minutes or more of the suite's time on a smaller example.
    """

    @pytest.mark.long
    @pytest.mark.xdist_group(f"fuzz-results-{k}")
    @seed(k)
    @settings(max_examples=CASES // PARTS + (k < CASES % PARTS), deadline=None,
              suppress_health_check=list(HealthCheck), phases=(Phase.explicit, Phase.reuse, Phase.generate))
    @given(hits=st.lists(damage(), min_size=1, max_size=3), reseal=st.booleans())
    def test(tmp_path_factory, capsys, hits, reseal):
        _case(tmp_path_factory, capsys, hits, reseal)

    return test


for _k in range(PARTS):
    globals()[f"test_malformed_result_files_{_k}"] = _part(_k)


def teardown_module():
    for outcome, n in sorted(OUTCOMES.items()):
        print(f"fuzz: report {outcome:<40} {n}")
    if os.environ.get("MOMPC_FUZZ_COUNTS"):
        with open(os.environ["MOMPC_FUZZ_COUNTS"], "w", newline="") as f:
            out = csv.writer(f)
            out.writerow(["label", "status", "count"])
            out.writerows(["report", outcome, n] for outcome, n in sorted(OUTCOMES.items()))
