"""Output paths that stay inside the output directory.

A name read from a result file (a scenario, a label) never becomes a path as it is:
:func:`slug` reduces it to letters, digits, ``.``, ``-`` and ``_`` (no leading dot, at most
80 characters), :class:`OutDir` hands out each slug once per report, and every path it
returns is checked, after resolving links, to lie inside the resolved output directory;
anything else raises :class:`reports.read.ResultFileError`.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from reports.read import ResultFileError

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def slug(name: str, fallback: str = "x") -> str:
    """``name`` as a safe file-name part: unsafe runs become ``_``, leading dots go, at most 80 characters."""
    s = _UNSAFE.sub("_", str(name)).lstrip(".")[:80]
    return s if s.strip("._-") else fallback


class OutDir:
    """The resolved output directory; :meth:`path` refuses anything outside it."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self._slugs: dict[str, str] = {}

    def path(self, *parts: str) -> Path:
        """``root / parts...``, resolved; ResultFileError unless it lies inside ``root``."""
        p = self.root.joinpath(*parts).resolve()
        if p != self.root and self.root not in p.parents:
            raise ResultFileError(p, "output path", f"lies outside the output directory {self.root}; refused")
        return p

    def slug(self, name: str) -> str:
        """The slug of ``name``, distinct from the slugs of every other name seen by this directory."""
        if name not in self._slugs:
            base = slug(name)
            taken = set(self._slugs.values())
            s, n = base, 2
            while s in taken:
                s, n = f"{base}-{n}", n + 1
            self._slugs[name] = s
        return self._slugs[name]


def write_text(path: str | Path, text: str) -> None:
    """``text`` into ``path`` atomically: a temporary file in the same directory, then a rename,
    so a killed run leaves the old file or the new one, never half of one (the one writer of the project)."""
    write_bytes(path, text.encode("utf-8"))


def write_bytes(path: str | Path, data: bytes) -> None:
    """``data`` into ``path`` atomically, as :func:`write_text`."""
    import os
    import tempfile

    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make every output owner-only
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_figure(fig: Any, path: str | Path, **savefig: Any) -> Path:
    """A matplotlib figure as PNG into ``path`` atomically (rendered in memory first), then closed."""
    import io

    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", **savefig)
    finally:
        plt.close(fig)
    write_bytes(path, buffer.getvalue())
    return path
