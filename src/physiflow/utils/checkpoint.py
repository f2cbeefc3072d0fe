"""Checkpoints: a directory of JSON and safetensors, written atomically, never pickled.

Layout (DESIGN.md): ``config.json`` (the resolved training config), ``model.safetensors``,
``trainer_state.safetensors`` (optimizer, RNG, step, normaliser statistics; JSON-able extras
in its metadata) and ``meta.json`` (step, model spec, versions); optionally ``data.safetensors``,
training data a trainer continues from (DAgger's aggregate), read only on resume and never
part of a shipped checkpoint. Each checkpoint is written to a
temporary sibling directory, fsynced, and renamed into place, so a crash leaves either the old
state or the new one. ``latest`` is a symlink swapped atomically.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from physiflow.errors import UserError

FILES = ("config.json", "model.safetensors", "trainer_state.safetensors", "meta.json")
DATA = "data.safetensors"


@dataclass
class Checkpoint:
    path: Path
    config: dict[str, Any]
    model: dict[str, Tensor]
    trainer: dict[str, Tensor]
    trainer_extra: dict[str, Any]
    meta: dict[str, Any]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json(path: Path, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())


def write_json_atomic(path: Path, obj: Any) -> None:
    """Replace ``path`` by ``obj`` as JSON: readers see the old file or the new one, whole."""
    tmp = path.with_name(f".{path.name}.tmp")
    _write_json(tmp, obj)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _contiguous(tensors: dict[str, Tensor]) -> dict[str, Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in tensors.items()}


def save_checkpoint(
    root: Path,
    name: str,
    *,
    config: dict[str, Any],
    model: dict[str, Tensor],
    trainer: dict[str, Tensor],
    trainer_extra: dict[str, Any],
    meta: dict[str, Any],
    keep: int | None = None,
    link_latest: bool = True,
    data: dict[str, Tensor] | None = None,
) -> Path:
    """Write ``root/name`` atomically, point ``root/latest`` at it (unless not
    ``link_latest``: a checkpoint shipped on its own), prune to ``keep``. ``data``: tensors
    the trainer continues from, in ``DATA`` (``load_data``)."""
    root.mkdir(parents=True, exist_ok=True)
    final = root / name
    tmp = root / f".tmp-{name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    _write_json(tmp / "config.json", config)
    save_file(_contiguous(model), str(tmp / "model.safetensors"))
    save_file(
        _contiguous(trainer),
        str(tmp / "trainer_state.safetensors"),
        metadata={"extra": json.dumps(trainer_extra)},
    )
    _write_json(tmp / "meta.json", meta)
    written = ["model.safetensors", "trainer_state.safetensors"]
    if data is not None:
        save_file(_contiguous(data), str(tmp / DATA))
        written.append(DATA)
    for f in written:
        with open(tmp / f, "rb") as fh:
            os.fsync(fh.fileno())
    _fsync_dir(tmp)
    if final.exists():
        trash = root / f".old-{name}-{os.getpid()}"
        os.rename(final, trash)
        os.rename(tmp, final)
        shutil.rmtree(trash)
    else:
        os.rename(tmp, final)
    if link_latest:
        link_tmp = root / f".latest-{os.getpid()}"
        if link_tmp.is_symlink() or link_tmp.exists():
            link_tmp.unlink()
        os.symlink(name, link_tmp)
        os.replace(link_tmp, root / "latest")
    _fsync_dir(root)
    if keep is not None:
        prune(root, keep)
    return final


def copy_for_inference(src: Path, dest: Path) -> Path:
    """Write checkpoint ``src`` to ``dest`` with what inference needs: config, model and meta,
    and an empty trainer state (no optimizer moments, RNG or rollout state): the form in
    which checkpoints ship. ``dest`` must not exist."""
    dest = Path(dest)
    if dest.exists():
        raise UserError(f"{dest} already exists; choose a new directory for the checkpoint")
    c = load_checkpoint(src)
    meta = {**c.meta, "inference_only": True}
    return save_checkpoint(
        dest.parent,
        dest.name,
        config=c.config,
        model=c.model,
        trainer={},
        trainer_extra={},
        meta=meta,
        link_latest=False,
    )


def list_checkpoints(root: Path) -> list[Path]:
    """Complete checkpoints under ``root``, oldest first (names are step numbers)."""
    if not root.is_dir():
        return []
    found = [
        p
        for p in root.iterdir()
        if p.is_dir()
        and not p.is_symlink()
        and p.name.isdigit()
        and all((p / f).exists() for f in FILES)
    ]
    return sorted(found, key=lambda p: int(p.name))


def prune(root: Path, keep: int) -> None:
    latest = (root / "latest").resolve() if (root / "latest").exists() else None
    for p in list_checkpoints(root)[:-keep]:
        if p.resolve() != latest:
            shutil.rmtree(p)


def latest_checkpoint(root: Path) -> Path | None:
    link = root / "latest"
    if link.exists() and all((link / f).exists() for f in FILES):
        return link.resolve()
    found = list_checkpoints(root)
    return found[-1] if found else None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"checkpoint file {path} cannot be read as JSON ({e})") from None


def _read_tensors(path: Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        return load_file(str(path)), metadata
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise UserError(f"checkpoint file {path} is truncated or corrupt ({e})") from None


def load_checkpoint(path: Path) -> Checkpoint:
    """Read and validate a checkpoint directory; every failure is a one-line UserError."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"checkpoint directory {path} does not exist")
    if not path.is_dir():
        raise UserError(f"checkpoint {path} is not a directory; expected one holding {FILES}")
    missing = [f for f in FILES if not (path / f).is_file()]
    if missing:
        raise UserError(
            f"checkpoint {path} is incomplete: missing {', '.join(missing)} "
            f"(a checkpoint holds {', '.join(FILES)})"
        )
    config = _read_json(path / "config.json")
    meta = _read_json(path / "meta.json")
    model, _ = _read_tensors(path / "model.safetensors")
    trainer, metadata = _read_tensors(path / "trainer_state.safetensors")
    try:
        extra = json.loads(metadata.get("extra", "{}"))
    except json.JSONDecodeError as e:
        raise UserError(
            f"checkpoint file {path / 'trainer_state.safetensors'}: bad metadata ({e})"
        ) from None
    return Checkpoint(path, config, model, trainer, extra, meta)


def load_data(path: Path) -> dict[str, Tensor] | None:
    """A checkpoint's ``DATA`` (None when it has none: committed checkpoints leave it out)."""
    file = Path(path) / DATA
    return _read_tensors(file)[0] if file.is_file() else None


def load_into(module: torch.nn.Module, state: dict[str, Tensor], source: Path) -> None:
    """``module.load_state_dict`` with a one-line error naming the first mismatch."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        which = f"missing {missing[0]}" if missing else f"unexpected {unexpected[0]}"
        raise UserError(
            f"checkpoint {source} does not match the model: {which} "
            f"({len(missing)} missing, {len(unexpected)} unexpected tensors)"
        )
    for key, value in state.items():
        if tuple(value.shape) != tuple(expected[key].shape):
            raise UserError(
                f"checkpoint {source} does not match the model: {key} has shape "
                f"{tuple(value.shape)}, the model expects {tuple(expected[key].shape)}"
            )
    module.load_state_dict(state)


class RunLock:
    """An exclusive lock on a run directory while one process trains into it. A second
    process (say, a ``--resume`` started while the first still runs) would otherwise truncate
    the first's metrics and interleave checkpoints; it gets a one-line error instead. The OS
    drops the lock when the holder exits, however it exits."""

    def __init__(self, out: Path):
        self.path = Path(out) / ".lock"
        self._file = None

    def acquire(self) -> RunLock:
        try:
            import fcntl
        except ImportError:  # no flock (Windows): run unlocked
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "a+")  # noqa: SIM115 - held for the run
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "?"
            f.close()
            raise UserError(
                f"{self.path.parent} is being written by another process (pid {holder}); "
                "wait for it to finish or stop it first"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        self._file = f
        return self

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing the descriptor releases the flock
            self._file = None
