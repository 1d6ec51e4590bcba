"""Backend options as frozen dataclasses, validated on construction.

Each backend declares its options as a subclass of :class:`Options` whose fields are
made with :func:`option` (default, check, one line of documentation). Constructing
the dataclass runs every check, so an options object that exists is valid; a bad
value raises ScenarioError naming ``solver.<key>``, the scenario table it came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Callable, Mapping

from problems.errors import ScenarioError
from problems.validate import number

Check = Callable[[str, Any], Any]


def option(default: Any, check: Check, doc: str) -> Any:
    """A dataclass field with its validator and its documentation."""
    return field(default=default, metadata={"check": check, "doc": doc})


def _time_limit(key: str, value: Any) -> float:
    return number(key, value, nonneg=True)


@dataclass(frozen=True)
class Options:
    """Base of every backend's options; subclasses add fields made with :func:`option`.

    ``time_limit`` is common to all: a solve that runs past it returns status ``timeout``
    (success False) and the closed loop goes on with the shifted plan; 0 means none.
    """

    time_limit: float = field(default=0.0, metadata={"check": _time_limit, "doc": "seconds per solve, 0: none"})

    def __post_init__(self) -> None:
        for f in fields(self):
            check = f.metadata.get("check")
            if check is not None:
                object.__setattr__(self, f.name, check(f"solver.{f.name}", getattr(self, f.name)))
        self.check()

    def check(self) -> None:
        """Checks across fields (raise ScenarioError); none by default."""

    @classmethod
    def from_table(cls, table: Mapping[str, Any] | None, backend: str) -> "Options":
        """The options of a scenario's ``[solver]`` table; an unknown key names itself."""
        known = [f.name for f in fields(cls)]
        for key in table or {}:
            if key not in known:
                raise ScenarioError(f"solver.{key}", f"unknown option for {backend} (known: {', '.join(known) or 'none'})")
        return cls(**dict(table or {}))

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def documentation(cls) -> list[tuple[str, Any, str]]:
        """(name, default, meaning) of every option."""
        return [(f.name, f.default, f.metadata.get("doc", "")) for f in fields(cls)]

    @classmethod
    def has(cls, name: str) -> bool:
        return any(f.name == name for f in fields(cls))
