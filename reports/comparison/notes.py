"""Sentences of the report whose facts come from the result files: never a name or a number typed in."""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from reports.runs import Run


def number(x: float) -> str:
    """A tolerance-like number as people write it: 1e-6, 2.5e-4, 0.05, 10."""
    if x == 0 or not math.isfinite(x) or 1e-2 <= abs(x) < 1e4:
        return f"{x:g}"
    mantissa, exponent = f"{x:.3e}".split("e")
    return f"{float(mantissa):g}e{int(exponent)}"


def names(items: Iterable[str]) -> str:
    """a; a and b; a, b and c."""
    items = list(dict.fromkeys(items))
    if len(items) < 2:
        return "".join(items)
    return ", ".join(items[:-1]) + " and " + items[-1]


def reference_names(runs: Sequence[Run], benchmarks: pd.DataFrame | None) -> list[str]:
    """The reference backends the result files name: runs whose record says reference, benchmarks marked so."""
    found = [r.backend_name for r in runs if r.is_reference]
    if benchmarks is not None and "extra_reference" in benchmarks:
        found += [str(s) for s, ref in zip(benchmarks["solver"], benchmarks["extra_reference"]) if ref is True]
    return list(dict.fromkeys(found))


def reference_phrase(refs: Sequence[str]) -> str:
    return f"the reference backend ({names(refs)})" if refs else "the reference backend (not named by these files)"


def missing_reference(runs: Sequence[Run]) -> str | None:
    """Why a scenario's closed loops have no speed-up, when none of them is marked as the reference."""
    if any(r.is_reference for r in runs):
        return None
    old = [r.config_label for r in runs if r.record is None]
    if old:
        return (f"run.json of {names(old)} has no backend_record, so which run is the reference is not recorded: "
                "no speed-up is computed, and none is guessed from a backend's name.")
    return "No run of this scenario is marked as the reference backend's (backend_record.reference): no speed-up."


def missing_benchmark_reference(benchmarks: pd.DataFrame) -> str | None:
    if "extra_reference" in benchmarks and benchmarks["extra_reference"].map(lambda v: v is True).any():
        return None
    return ("These benchmark files mark no benchmark as the reference's (extra_info.reference): "
            "no speed-up is computed.")


def _tolerances(solves: pd.DataFrame, runs: Sequence[Run]) -> dict[str, float]:
    """Agreement tolerance per configuration label: solves.csv's agreement_tol, else the runs' records."""
    tol: dict[str, float] = {}
    if "agreement_tol" in solves:
        for label, g in solves.groupby("solver", sort=False):
            v = g["agreement_tol"].dropna()
            if len(v):
                tol[str(label)] = float(v.iloc[0])
    for r in runs:
        if r.record and r.config_label in set(solves["solver"].astype(str)):
            tol.setdefault(r.config_label, float(r.record["agreement_tol"]))
    return tol


def tolerance_sentence(solves: pd.DataFrame, runs: Sequence[Run]) -> str:
    """'agrees': which tolerance each configuration is held to, grouped, with the records' reasons."""
    tol = _tolerances(solves, runs)
    if not tol:
        return ("'agrees': objective gap within the configuration's tolerance, which these files do not record "
                "(solves.csv has no agreement_tol column and no run has a backend_record).")
    why = {r.config_label: r.record.get("approximate") for r in runs if r.record and r.record.get("approximate")}
    groups: dict[float, list[str]] = {}
    for label, t in tol.items():
        groups.setdefault(t, []).append(label)
    parts = []
    for t, labels in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        reasons = sorted({why[label] for label in labels if label in why})
        parts.append(f"{number(t)} for {names(labels)}" + (f" (approximate by design: {'; '.join(reasons)})"
                                                          if reasons else ""))
    unknown = sorted(set(solves["solver"].astype(str)) - set(tol))
    tail = f"; not recorded for {names(unknown)}" if unknown else ""
    return f"'agrees': |objective gap| within the configuration's agreement tolerance: {'; '.join(parts)}{tail}."


def solve_states(solves: pd.DataFrame) -> str:
    """Which steps of the reference closed loop the solve study sampled."""
    if "step" not in solves or solves["step"].dropna().empty:
        return "At states of the reference closed loop"
    steps = np.unique(solves["step"].dropna().to_numpy(dtype=int))
    gaps = np.unique(np.diff(steps))
    if len(steps) > 2 and len(gaps) == 1:
        return (f"At the states every {int(gaps[0])} steps of the reference closed loop "
                f"(steps {steps[0]} to {steps[-1]})")
    return f"At the states of steps {', '.join(map(str, steps))} of the reference closed loop"


def scaling_sentence(scaling: pd.DataFrame) -> str:
    steps = sorted({int(s) for s in scaling["steps"].dropna() if s > 0}) if "steps" in scaling else []
    timed = f" over {names([str(s) for s in steps])} timed warm steps per run" if steps else ""
    return (f"Median solve time per warm closed-loop step{timed}, per horizon N; "
            "slope = least-squares fit of log t on log N.")
