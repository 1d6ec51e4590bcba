"""The one error type for bad user input (scenario files, CLI arguments)."""

from __future__ import annotations


class ScenarioError(ValueError):
    """Bad input, reported as ``error: <field>: <what is wrong>`` with exit code 2.

    ``field`` is the dotted name of the offending key (``mpc.horizon``,
    ``path.radius``) or a short subject (``scenario``, ``solver``) when no
    single key is at fault.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message
