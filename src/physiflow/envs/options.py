"""Task options from the command line: ``--env-option push.force_n=30,120``.

Each option is ``PATH=VALUE``, where ``PATH`` names a field of the task's config dataclass
(dots descend into nested configs such as ``push`` or ``randomization``). The options become
tyro arguments against the config's own dataclass (``push.force_n=30,120`` is
``--push.force-n 30 120``), so values are parsed by the fields' types: numbers,
``true``/``false`` (or ``1``/``0``), strings, and comma-separated tuples. The config's own
checks then run on the result, so an out-of-range value is the same one-line error as in
Python; every other mistake is a one-line error too, never a help screen.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import typing
import warnings
from collections.abc import Sequence
from typing import Any

import tyro
from tyro.constructors import ConstructorRegistry, PrimitiveConstructorSpec, PrimitiveTypeInfo

from physiflow.errors import UserError

_REGISTRY = ConstructorRegistry()
_TRUE, _FALSE = ("true", "1"), ("false", "0")


@_REGISTRY.primitive_rule
def _bool_rule(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
    """Booleans spelled as on a command line (tyro's own rule takes only True and False)."""
    if info.type is not bool:
        return None

    def parse(args: list[str]) -> bool:
        text = args[0].lower()
        if text not in _TRUE + _FALSE:
            raise ValueError(f"{args[0]!r} is not a bool")
        return text in _TRUE

    return PrimitiveConstructorSpec(
        nargs=1,
        metavar="{true,false}",
        instance_from_str=parse,
        is_instance=lambda x: isinstance(x, bool),
        str_from_instance=lambda x: ["true" if x else "false"],
    )


def apply_options(config: Any, options: Sequence[str]) -> Any:
    """``config`` with each ``PATH=VALUE`` of ``options`` set (a new frozen dataclass)."""
    if not options:
        return config
    args, parsed = [], []
    for option in options:
        path, sep, value = option.partition("=")
        if not sep or not path:
            raise UserError(f"--env-option {option!r}: expected PATH=VALUE, e.g. push.enabled=0")
        kind = _field_type(config, path.split("."), option)
        tokens = _tokens("--" + path.replace("_", "-"), value, kind)
        args += tokens
        parsed.append((option, value, kind, tokens))
    try:
        return _cli(config, args)
    except SystemExit:
        # tyro refuses a value without saying which in a form worth passing on: find the
        # option it refuses on its own, and name it and the type it expects.
        for option, value, kind, tokens in parsed:
            try:
                _cli(config, tokens)
            except SystemExit:
                raise UserError(_bad_value(option, value, kind)) from None
            except UserError:
                pass
        raise UserError(f"--env-option {' '.join(options)!r}: not a valid set of options") from None


def _cli(config: Any, args: list[str]) -> Any:
    """tyro against the config's dataclass, with ``config`` as the defaults; it prints nothing
    (a bad value raises SystemExit) and the config's ``__post_init__`` checks run."""
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        return tyro.cli(
            type(config),
            default=config,
            args=args,
            console_outputs=False,
            add_help=False,
            config=(tyro.conf.FlagConversionOff,),
            registry=_REGISTRY,
        )


def _tokens(flag: str, value: str, kind: Any) -> list[str]:
    """tyro's arguments for one option: a tuple's items one by one; any other value joined to
    its flag, so that one starting with a dash is still a value."""
    if typing.get_origin(kind) is tuple:
        return [flag, *(t.strip() for t in value.split(","))]
    return [f"{flag}={value}"]


def _bad_value(option: str, value: str, kind: Any) -> str:
    if typing.get_origin(kind) is tuple:
        args = typing.get_args(kind)
        if len(args) == 2 and args[1] is Ellipsis:
            expected = f"comma-separated values ({_type_name(args[0])}, ...)"
        else:
            names = ", ".join(_type_name(a) for a in args)
            expected = f"{len(args)} comma-separated values ({names})"
        return f"--env-option {option!r}: expected {expected}, got {value!r}"
    if typing.get_origin(kind) is typing.Literal:
        choices = ", ".join(str(a) for a in typing.get_args(kind))
        return f"--env-option {option!r}: expected one of {choices}, got {value!r}"
    return f"--env-option {option!r}: {value!r} is not a {_type_name(kind)}"


def _type_name(kind: Any) -> str:
    return getattr(kind, "__name__", str(kind))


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


def _field_type(config: Any, path: list[str], option: str) -> Any:
    """The type of the field ``path`` names in ``config``, or a one-line error naming the
    options there are."""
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
        return _field_type(current, path[1:], option)
    if len(path) > 1:
        raise UserError(f"--env-option {option!r}: {name} has no fields")
    return typing.get_type_hints(type(config))[name]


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
