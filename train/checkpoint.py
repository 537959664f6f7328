"""Atomic, pickle-free checkpoints: tensors in safetensors, everything else as JSON metadata.

A checkpoint is a single ``.safetensors`` file whose header metadata holds one JSON document
under the key ``"ivs"``, so weights, optimizer state, epoch counter and history can never get
out of step: the file is written to a temporary name beside the target, fsynced, and renamed
over it. A killed trainer leaves either the previous checkpoint or the new one.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, safe_open, save_file

from deploy.core.files import replace_into

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "load_checkpoint",
    "read_meta",
    "save_checkpoint",
]

META_KEY = "ivs"
_UMASK = os.umask(0)
os.umask(_UMASK)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic(path: Path, write: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the file normal permissions
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        replace_into(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file + fsync + rename)."""
    _atomic(Path(path), lambda tmp: Path(tmp).write_bytes(data))


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def save_checkpoint(
    path: str | Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any]
) -> None:
    """Atomically write ``tensors`` and the JSON-serialisable ``meta`` to one safetensors file."""
    flat = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    header = {META_KEY: json.dumps(meta, sort_keys=True)}
    _atomic(Path(path), lambda tmp: save_file(flat, tmp, metadata=header))


def read_meta(path: str | Path) -> dict[str, Any]:
    """The JSON metadata of a checkpoint without loading its tensors."""
    with safe_open(str(path), framework="pt") as f:
        header = f.metadata() or {}
    if META_KEY not in header:
        raise ValueError(f"{path}: not an IVS checkpoint (no '{META_KEY}' metadata)")
    return json.loads(header[META_KEY])


def load_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Tensors and metadata of a checkpoint written by :func:`save_checkpoint`."""
    return load_file(str(path)), read_meta(path)
