"""Crash-safe checkpoints: atomic writes that keep the previous file, and a resume that skips
corrupt ones.

Lightning's own atomic save (2.6) stages the bytes in a temporary file that may live on another
filesystem; when that filesystem is full, the move destroys the previous ``last.ckpt``.
`AtomicCheckpointIO` serialises to memory first, writes a temporary file *in the checkpoint's own
directory* (fsync'd), keeps the file it is about to replace as ``<name>.prev`` and only then
``os.replace``-s the new file into place. Whatever fails (disk full, read-only folder, a kill
mid-write), the last two good checkpoints survive and no partial file carries the real name.

`newest_valid_checkpoint` picks the checkpoint to resume from: newest first, each one loaded,
corrupt or truncated ones skipped with a warning. `load_checkpoint` loads one explicitly given
checkpoint and turns any unpickling/zip error into a `CorruptCheckpointError` naming the file.
"""

from __future__ import annotations

import io
import logging
import os
import pickle
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

log = logging.getLogger("nrio.checkpoint")

PREV_SUFFIX = ".prev"
CHECKPOINT_KEY = "nrio"  # what NRIOModule adds to its checkpoints: the model's config


class CorruptCheckpointError(RuntimeError):
    """A checkpoint file exists but cannot be loaded (truncated, corrupt or not a checkpoint)."""

    def __init__(self, path: str | Path, reason: str, message: str | None = None):
        self.path, self.reason = str(path), reason
        super().__init__(message or f"{self.path}: corrupt or truncated checkpoint ({reason})")


class UnsafeCheckpointError(CorruptCheckpointError):
    """A checkpoint holds Python objects beyond tensors and plain data: loading it could run
    code, so it is refused (checkpoints load with ``torch.load(weights_only=True)``)."""

    def __init__(self, path: str | Path, reason: str):
        super().__init__(
            path,
            reason,
            f"{path}: refused to load: the checkpoint holds Python objects beyond tensors and "
            f"plain data, which could run code ({reason}); nrio's own checkpoints hold none",
        )


def atomic_write_bytes(path: str | Path, data: bytes, keep_previous: bool = False) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same directory + os.replace.

    With ``keep_previous`` an existing ``path`` is kept as ``path.prev`` (hard link, or a copy on
    filesystems without links) before it is replaced, so the last two versions survive. On any
    error the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    tmp = Path(tmp)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if keep_previous and path.is_file():
            _keep_previous(path)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _keep_previous(path: Path) -> None:
    prev = path.with_name(path.name + PREV_SUFFIX)
    staged = path.with_name(f".{prev.name}.tmp")
    staged.unlink(missing_ok=True)
    try:
        os.link(path, staged)
    except OSError:  # no hard links here (e.g. some network filesystems): copy instead
        shutil.copy2(path, staged)
    os.replace(staged, prev)


class AtomicCheckpointIO(TorchCheckpointIO):
    """`TorchCheckpointIO` that never leaves a partial checkpoint and keeps the previous one.

    Use: ``Trainer(..., plugins=[AtomicCheckpointIO()])``.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path, storage_options: Any | None = None
    ) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} does not take storage_options")
        buf = io.BytesIO()
        torch.save(checkpoint, buf)  # serialisation errors happen before the disk is touched
        atomic_write_bytes(path, buf.getvalue(), keep_previous=True)

    def load_checkpoint(self, path, map_location=None, weights_only: bool | None = None):
        return load_checkpoint(path, map_location=map_location or "cpu", weights_only=weights_only)

    def remove_checkpoint(self, path) -> None:
        super().remove_checkpoint(path)
        Path(str(path) + PREV_SUFFIX).unlink(missing_ok=True)


def load_checkpoint(path: str | Path, map_location="cpu", weights_only: bool | None = True):
    """Load one checkpoint as data (``weights_only``: tensors, containers and plain values,
    never code); a corrupt or truncated file raises `CorruptCheckpointError`.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        UnsafeCheckpointError: naming the file, if it holds other Python objects.
        CorruptCheckpointError: naming the file, if it cannot be loaded or is not a Lightning
            checkpoint (a dict with a ``state_dict``).
    """
    weights_only = True if weights_only is None else weights_only
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise CorruptCheckpointError(path, "empty file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=weights_only)
    except pickle.UnpicklingError as e:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        if weights_only and found:  # a class or function of its own: it could run code
            raise UnsafeCheckpointError(path, f"it refers to {found.group(1)}") from None
        raise CorruptCheckpointError(path, f"{type(e).__name__}: {e}") from e
    except Exception as e:  # zip/pickle/EOF errors all mean the same thing here
        raise CorruptCheckpointError(path, f"{type(e).__name__}: {e}") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CorruptCheckpointError(path, "not a Lightning checkpoint (no 'state_dict')")
    return ckpt


def strip_checkpoint(src: str | Path, dst: str | Path) -> Path:
    """A copy of the checkpoint ``src`` with what inference needs alone (the weights and the
    ``nrio`` entry: the model's config, its ULS prior options, range biases, step assembly),
    without the optimizer and callback states: the checkpoints shipped with the package."""
    ckpt = load_checkpoint(src)
    slim = {"state_dict": ckpt["state_dict"], CHECKPOINT_KEY: ckpt.get(CHECKPOINT_KEY)}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(slim, dst)
    return dst


def checkpoint_candidates(ckpt_dir: str | Path) -> list[Path]:
    """The ``*.ckpt`` and ``*.ckpt.prev`` files of a directory, newest first (``last`` on ties)."""
    d = Path(ckpt_dir)
    if not d.is_dir():
        return []
    files = [p for p in d.iterdir() if p.is_file() and p.name.endswith((".ckpt", ".ckpt.prev"))]

    def key(p: Path):
        return (-p.stat().st_mtime_ns, p.name.endswith(PREV_SUFFIX), not p.name.startswith("last"))

    return sorted(files, key=key)


def newest_valid_checkpoint(ckpt_dir: str | Path) -> Path | None:
    """The newest checkpoint of ``ckpt_dir`` that loads, or None if there is none.

    Corrupt or truncated candidates are skipped with a logged warning naming them.
    """
    for p in checkpoint_candidates(ckpt_dir):
        try:
            load_checkpoint(p)
        except CorruptCheckpointError as e:
            log.warning("skipping %s", e)
            continue
        return p
    return None
