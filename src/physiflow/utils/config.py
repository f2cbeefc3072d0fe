"""Config dataclasses from plain JSON values (``config.json``), and back."""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import Any


def to_plain(cfg: Any) -> dict[str, Any]:
    """A config dataclass as plain JSON values (paths as strings, tuples as lists): what
    ``config.json`` holds, and compares equal to it once read back."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def from_plain(cls: type, value: Any) -> Any:
    """``value`` (dicts, lists, strings as JSON gives them) as an instance of ``cls``:
    nested dataclasses rebuilt, lists turned into the tuples the fields declare, paths into
    ``Path``. Their ``__post_init__`` checks run as for any construction."""
    if value is None:
        return None
    if dataclasses.is_dataclass(cls):
        hints = typing.get_type_hints(cls, include_extras=False)
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(value) - names)
        if unknown:
            raise TypeError(f"{cls.__name__} has no fields {unknown}")
        return cls(**{k: from_plain(hints[k], v) for k, v in value.items()})
    origin = typing.get_origin(cls)
    if origin is tuple:
        args = typing.get_args(cls)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(from_plain(args[0], v) for v in value)
        return tuple(from_plain(a, v) for a, v in zip(args, value, strict=True))
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        options = [a for a in typing.get_args(cls) if a is not type(None)]
        return from_plain(options[0], value) if len(options) == 1 else value
    if cls is Path:
        return Path(value)
    return value
