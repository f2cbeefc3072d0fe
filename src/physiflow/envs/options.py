"""Task options from the command line: ``--env-option push.force_n=30,120``.

Each option is ``PATH=VALUE``, where ``PATH`` names a field of the task's config dataclass
(dots descend into nested configs such as ``push`` or ``randomization``) and ``VALUE`` is
parsed by the field's type: numbers, ``true``/``false``, strings, and comma-separated tuples.
The config's own checks then run on the result, so an out-of-range value is the same
one-line error as in Python.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Sequence
from typing import Any

from physiflow.errors import UserError


def apply_options(config: Any, options: Sequence[str]) -> Any:
    """``config`` with each ``PATH=VALUE`` of ``options`` set (a new frozen dataclass)."""
    for option in options:
        path, sep, value = option.partition("=")
        if not sep or not path:
            raise UserError(f"--env-option {option!r}: expected PATH=VALUE, e.g. push.enabled=0")
        config = _set(config, path.split("."), value, option)
    return config


def option_names(config: Any, prefix: str = "") -> list[str]:
    """Every settable ``PATH`` of ``config``, for error messages and help."""
    names = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            names += option_names(value, f"{prefix}{f.name}.")
        else:
            names.append(prefix + f.name)
    return names


def _set(config: Any, path: list[str], value: str, option: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(config)}
    name = path[0]
    if name not in fields:
        raise UserError(
            f"--env-option {option!r}: {type(config).__name__} has no option {name!r}; "
            f"expected one of {', '.join(option_names(config))}"
        )
    current = getattr(config, name)
    if dataclasses.is_dataclass(current):
        if len(path) == 1:
            raise UserError(f"--env-option {option!r}: {name} is a group; set one of its fields")
        new = _set(current, path[1:], value, option)
    elif len(path) > 1:
        raise UserError(f"--env-option {option!r}: {name} has no fields")
    else:
        kind = typing.get_type_hints(type(config))[name]
        new = _parse(value, kind, option)
    return dataclasses.replace(config, **{name: new})


def _parse(text: str, kind: Any, option: str) -> Any:
    if typing.get_origin(kind) is tuple:
        args = typing.get_args(kind)
        items = [t.strip() for t in text.split(",")]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_parse(t, args[0], option) for t in items)
        if len(items) != len(args):
            raise UserError(f"--env-option {option!r}: expected {len(args)} comma-separated values")
        return tuple(_parse(t, a, option) for t, a in zip(items, args, strict=True))
    try:
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        if kind in (int, float, str):
            return kind(text)
    except ValueError:
        raise UserError(f"--env-option {option!r}: {text!r} is not a {kind.__name__}") from None
    raise UserError(f"--env-option {option!r}: options of type {kind} cannot be set here")
