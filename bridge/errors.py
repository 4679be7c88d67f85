"""Error hierarchy of the project.

One root per package (``BridgeError``); subclasses carry the fields a caller needs
and may also subclass a builtin so generic handlers still work. Library code raises
these; only command-line entry points turn them into a message and an exit code.
"""

from __future__ import annotations

from typing import Any


class BridgeError(Exception):
    """Root of every error raised on purpose by this project."""


class ConfigError(BridgeError, ValueError):
    """A configuration value is invalid.

    ``field`` names the setting, ``value`` is what was given, ``fix`` says what to do.
    """

    def __init__(self, field: str, value: Any, problem: str, fix: str = "") -> None:
        self.field = field
        self.value = value
        self.problem = problem
        self.fix = fix
        msg = f"{field}={value!r}: {problem}"
        if fix:
            msg += f" ({fix})"
        super().__init__(msg)
