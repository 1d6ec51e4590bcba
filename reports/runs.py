"""One closed-loop run directory (``run.json``, ``trajectory.csv``, ``path.csv``, ``summary.json``, ``manifest.json``).

A directory is trusted only with a complete manifest whose run key equals run.json's and whose
hashes match the files: a run killed before its manifest was written, files of two runs mixed
in one directory, or a file edited afterwards are refused with the file and field named.

What the run says about its backend comes from run.json's ``backend_record`` (docs/formats.md);
a run written before that record existed has its label in ``label``, its solver in ``solver``,
and no answer to "is this the reference backend?" (:attr:`Run.is_reference` is None then).
Reads result files only; imports nothing from ``problems``, ``solvers`` or ``bench``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from reports.read import (MANIFEST, MANIFEST_FILE, PATH, RUN, RUN_FILES, SUMMARY, TRAJECTORY, ResultFileError, read_json,
                          read_table, true_mask)


@dataclass
class Run:
    """One closed-loop run as read from its directory."""

    label: str
    meta: dict[str, Any]
    traj: pd.DataFrame
    path: pd.DataFrame
    summary: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    @property
    def failed(self) -> np.ndarray:
        """Boolean mask of the trajectory rows whose solve failed (success is False; missing is not)."""
        return self.traj["success"].eq(False).fillna(False).to_numpy(dtype=bool)

    @property
    def ok(self) -> np.ndarray:
        """Boolean mask of the rows whose solve succeeded."""
        return true_mask(self.traj["success"])

    @property
    def record(self) -> dict[str, Any] | None:
        """run.json's ``backend_record``, or None for a run written without one."""
        return self.meta.get("backend_record")

    @property
    def config_label(self) -> str:
        """The backend configuration label: the record's; else the label of a comparison run, else the solver."""
        if self.record:
            return str(self.record["label"])
        if "backend" in self.meta:
            return str(self.meta.get("label") or self.label)
        return str(self.meta.get("solver") or self.label)

    @property
    def backend_name(self) -> str:
        if self.record:
            return str(self.record["name"])
        return str(self.meta.get("backend") or self.meta.get("solver") or self.label)

    @property
    def is_reference(self) -> bool | None:
        """Whether the record marks this as a run of the reference backend; None when not recorded."""
        return bool(self.record["reference"]) if self.record else None

    @property
    def scenario(self) -> str:
        return str(self.meta.get("scenario") or "")


def _manifest(run_dir: Path) -> dict:
    file = run_dir / MANIFEST_FILE
    if not file.exists():
        raise ResultFileError(file, "file", "missing: the run did not finish, or was written before run "
                                            "directories had manifests (run it again)")
    manifest = read_json(file, MANIFEST)
    if manifest["complete"] is not True:
        raise ResultFileError(file, "complete", "not true: the run did not finish")
    return manifest


def _check_files(run_dir: Path, manifest: dict, meta: dict) -> None:
    """The files' hashes and run.json's run key against the manifest; raises ResultFileError."""
    for name in RUN_FILES:
        expected = manifest["files"].get(name)
        if expected is None:
            raise ResultFileError(run_dir / MANIFEST_FILE, f"files.{name}", "missing")
        if hashlib.sha256((run_dir / name).read_bytes()).hexdigest() != expected:
            raise ResultFileError(run_dir / name, "sha256", "differs from the manifest's: the file changed after "
                                                          "the run, or belongs to another run")
    if meta.get("run_key") != manifest["run_key"]:  # a second check, should a forger rehash run.json
        raise ResultFileError(run_dir / "run.json", "run_key",
                              f"{meta.get('run_key')!r} is not the manifest's {manifest['run_key']!r}")


def load_run(run_dir: str | Path) -> Run:
    """Read ``trajectory.csv``, ``path.csv``, ``run.json`` and ``summary.json`` of one run.

    The manifest must be complete; each file is then checked against its format, and last
    against the manifest's hash (so a malformed file is named for what is wrong in it).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ResultFileError(run_dir, "run directory", "does not exist")
    manifest = _manifest(run_dir)
    meta = read_json(run_dir / "run.json", RUN)
    traj = read_table(run_dir / "trajectory.csv", TRAJECTORY)
    if traj.empty:
        raise ResultFileError(run_dir / "trajectory.csv", "rows", "no rows")
    path = read_table(run_dir / "path.csv", PATH)
    summary = read_json(run_dir / "summary.json", SUMMARY)
    if summary.get("steps") is not None and len(traj) != summary["steps"] + 1:
        raise ResultFileError(run_dir / "trajectory.csv", "rows", f"{len(traj)}, but summary.json says "
                              f"{summary['steps']} steps ({summary['steps'] + 1} rows)")
    _check_files(run_dir, manifest, meta)
    label = str(meta.get("label") or run_dir.name)
    return Run(label=label, meta=meta, traj=traj, path=path, summary=summary, source=run_dir)
