"""Check a configuration dataclass's field values against their annotations.

Configuration arrives from TOML, where any key can hold any type; a wrong one must be a
:class:`~bridge.errors.ConfigError` naming the field, never a ``TypeError`` from deep
inside. Numbers follow TOML's meaning: an integer is fine where a float is expected,
``true`` is not a number.

Example::

    check_field_types(cfg)   # in __post_init__, before the range checks
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any

from bridge.errors import ConfigError

__all__ = ["check_field_types"]


def check_field_types(obj: Any, prefix: str = "") -> None:
    """Raise ``ConfigError(prefix + field, value, "must be ...")`` for the first mistyped
    field (``prefix``: where the fields sit in the file, e.g. ``"sim."``)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        tp = hints[f.name]
        if not _matches(value, tp):
            raise ConfigError(prefix + f.name, value, f"must be {_describe(tp)}")


def _matches(value: Any, tp: Any) -> bool:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in args)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if origin is typing.Literal:
        return any(type(value) is type(a) and value == a for a in args)
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        if len(value) != len(args):
            return False
        return all(_matches(v, a) for v, a in zip(value, args, strict=True))
    return isinstance(value, origin or tp)


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}"
        return f"a list of {len(args)}: {', '.join(_describe(a) for a in args)}"
    names = {bool: "true or false", int: "a whole number", float: "a number", str: "a string",
             Path: "a file path", type(None): "unset"}  # fmt: skip
    return names.get(tp, f"a {getattr(tp, '__name__', tp)}")
