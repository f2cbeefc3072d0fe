"""Task options from the command line: ``--env-option push.force_n=30,120``.

Each option is ``PATH=VALUE``, where ``PATH`` names a field of the task's config dataclass
(dots descend into nested configs such as ``push`` or ``randomization``) and ``VALUE`` is
parsed by the field's type: numbers, ``true``/``false``, strings, and comma-separated tuples.
The config's own checks then run on the result, so an out-of-range value is the same
one-line error as in Python.
"""

from __future__ import annotations

import dataclasses
import math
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


# -- checks the task configs run on themselves -----------------------------------------------


def check_positive(name: str, value: float, allow_zero: bool = False) -> None:
    """A one-line error unless ``value`` is finite and > 0 (>= 0 with ``allow_zero``)."""
    if not (math.isfinite(value) and (value >= 0 if allow_zero else value > 0)):
        raise UserError(f"{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {value}")


def check_range(name: str, pair: tuple, minimum: float, strict: bool = False) -> None:
    """A one-line error unless ``pair`` is a finite ``(low, high)`` with
    ``minimum <= low <= high`` (``minimum < low`` when ``strict``)."""
    ok = len(pair) == 2 and all(math.isfinite(x) for x in pair) and pair[0] <= pair[1]
    if not (ok and (pair[0] > minimum if strict else pair[0] >= minimum)):
        bound = f"{minimum} < low" if strict else f"{minimum} <= low"
        raise UserError(
            f"{name} must be finite (low, high) with {bound} <= high, got {tuple(pair)}"
        )


def check_timing(sim_dt: float, ctrl_dt: float, episode_s: float) -> None:
    """Physics step, policy step and episode length of a control task."""
    for name, value in (("sim_dt", sim_dt), ("ctrl_dt", ctrl_dt), ("episode_s", episode_s)):
        check_positive(name, value)
    ratio = ctrl_dt / sim_dt
    if abs(ratio - round(ratio)) > 1e-6 or ratio < 1:
        raise UserError(f"ctrl_dt {ctrl_dt} must be a multiple of sim_dt {sim_dt}")
    if round(episode_s / ctrl_dt) < 1:
        raise UserError(f"episode_s {episode_s} must be at least one control step ({ctrl_dt} s)")
