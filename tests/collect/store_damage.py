"""Ways to damage a demo store on disk: the corruption tests and ``scripts/probe_stores.py``.

Each damage is a function ``damage(store, rng)`` that alters one store in place, bypassing
``collect.store`` (raw file writes, or plain zarr for values), and returns what it did and the
words the store's reader must use when it refuses the store (``Damage.expect``). `DAMAGES`
names every kind; `LOCK_CONTENTS` are lock files no writer of ours wrote.

A test helper, not part of the product (it writes through plain zarr, which only
``collect.store`` may import): it tests the store's defences from the outside, against the
files a failing disk, a careless copy or a hostile user could leave behind.
"""

from __future__ import annotations

import builtins
import contextlib
import errno
import json
import os
import shutil
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

__all__ = [
    "DAMAGES",
    "LOCK_CONTENTS",
    "Damage",
    "chunk_files",
    "image_chunks_hit_a_full_disk",
    "writes_fail_under",
]


@dataclass(frozen=True)
class Damage:
    """What one damage did, and a phrase the reader's error must contain."""

    kind: str
    detail: str
    expect: str


def chunk_files(store: Path, array: str) -> list[Path]:
    """The chunk files of ``array`` (e.g. ``data/rgb``), in a stable order."""
    folder = Path(store) / array
    return sorted(p for p in folder.iterdir() if not p.name.startswith("."))


def _pick_chunk(store: Path, rng: np.random.Generator, array: str = "data/rgb") -> Path:
    files = chunk_files(store, array)
    return files[int(rng.integers(len(files)))]


def _truncate_at(offset: str) -> Callable[[Path, np.random.Generator], Damage]:
    """Cut an rgb chunk to ``offset`` bytes: 'header' (inside the 16-byte header), 'mid', ..."""

    def damage(store: Path, rng: np.random.Generator) -> Damage:
        chunk = _pick_chunk(store, rng)
        raw = chunk.read_bytes()
        cut = {
            "zero": 0,
            "header": int(rng.integers(1, 16)),
            "after-header": 16,
            "mid": int(rng.integers(17, len(raw) - 1)),
            "last-byte": len(raw) - 1,
        }[offset]
        chunk.write_bytes(raw[:cut])
        return Damage(f"truncate-{offset}", f"{chunk.name} cut to {cut} of {len(raw)} bytes", "")

    return damage


def _same_length(fill: str) -> Callable[[Path, np.random.Generator], Damage]:
    def damage(store: Path, rng: np.random.Generator) -> Damage:
        chunk = _pick_chunk(store, rng)
        n = chunk.stat().st_size
        raw = bytes(n) if fill == "zeros" else rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        chunk.write_bytes(raw)
        return Damage(f"{fill}-chunk", f"{chunk.name}: {n} bytes of {fill}", "")

    return damage


def larger_header(store: Path, rng: np.random.Generator) -> Damage:
    """The chunk's Blosc header states a larger compressed size than the file has."""
    chunk = _pick_chunk(store, rng)
    raw = bytearray(chunk.read_bytes())
    (cbytes,) = struct.unpack_from("<I", raw, 12)
    struct.pack_into("<I", raw, 12, cbytes + int(rng.integers(1, 1 << 20)))
    chunk.write_bytes(bytes(raw))
    return Damage("larger-header", f"{chunk.name}: header says more than {cbytes} bytes", "")


def flipped_body(store: Path, rng: np.random.Generator) -> Damage:
    """A few bytes flipped past the header: the header is sound, the stream or data is not."""
    chunk = _pick_chunk(store, rng)
    raw = bytearray(chunk.read_bytes())
    for at in rng.integers(16, len(raw), 4):
        raw[at] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    return Damage("flipped-body", f"{chunk.name}: 4 bytes flipped", "episode ")  # or digest


def missing_chunk(store: Path, rng: np.random.Generator) -> Damage:
    chunk = _pick_chunk(store, rng)
    chunk.unlink()
    return Damage("missing-chunk", f"{chunk.name} deleted", "missing")


def truncated_meta_chunk(store: Path, rng: np.random.Generator) -> Damage:
    array = ("meta/peg", "meta/subtask", "meta/episode_ends")[int(rng.integers(3))]
    chunk = _pick_chunk(store, rng, array)
    raw = chunk.read_bytes()
    chunk.write_bytes(raw[: int(rng.integers(0, len(raw)))])
    return Damage("truncate-meta", f"{array}/{chunk.name} truncated", "")


def _episode(store: Path, rng: np.random.Generator) -> int:
    n = zarr.open_array(str(store / "meta" / "episode_ends"), mode="r").shape[0]
    return int(rng.integers(n))


def set_meta(store: Path, key: str, i: int, value: object) -> None:
    """``meta/<key>[i] = value`` through plain zarr, as a one-row slice (a scalar string assigned
    to a string array does not encode with numpy 1.x)."""
    arr = zarr.open_array(str(store / "meta" / key), mode="r+", zarr_format=2)
    if arr.dtype.kind in "OT":
        block = np.empty(1, dtype=object)
        block[0] = value
    else:
        block = np.asarray(value, dtype=arr.dtype).reshape(1, *arr.shape[1:])
    arr[i : i + 1] = block


def _peg(value: int) -> Callable[[Path, np.random.Generator], Damage]:
    def damage(store: Path, rng: np.random.Generator) -> Damage:
        i = _episode(store, rng)
        set_meta(store, "peg", i, value)
        return Damage(f"peg-{value}", f"meta/peg[{i}] = {value}", f"episode {i}: bad meta row")

    return damage


def swapped_subtask(store: Path, rng: np.random.Generator) -> Damage:
    """pick <-> place on one episode: in range, so only the row digest can tell."""
    i = _episode(store, rng)
    was = str(zarr.open_array(str(store / "meta" / "subtask"), mode="r")[i])
    set_meta(store, "subtask", i, {"pick": "place", "place": "pick"}[was])
    return Damage("swapped-subtask", f"meta/subtask[{i}] swapped", f"episode {i}: meta row")


def nan_peg_px(store: Path, rng: np.random.Generator) -> Damage:
    i = _episode(store, rng)
    set_meta(store, "peg_px", i, [float("nan"), 10.0])
    return Damage("nan-peg-px", f"meta/peg_px[{i}] = (nan, 10)", f"episode {i}: bad meta row")


def altered_data(store: Path, rng: np.random.Generator) -> Damage:
    """A valid chunk with other values (rewritten through zarr): only the data digest tells."""
    arr = zarr.open_array(str(store / "data" / "encoder_xy"), mode="r+", zarr_format=2)
    t = int(rng.integers(arr.shape[0]))
    arr[t] = np.asarray(arr[t]) + 1.0
    return Damage("altered-data", f"data/encoder_xy[{t}] += 1 mm", "does not match its digest")


def _edit_zarray(store: Path, array: str, **changes: object) -> None:
    spec_file = store / array / ".zarray"
    spec = json.loads(spec_file.read_text())
    spec.update(changes)
    spec_file.write_text(json.dumps(spec))


def pickle_filter(store: Path, rng: np.random.Generator) -> Damage:
    array = ("data/roll", "data/rgb", "meta/subtask")[int(rng.integers(3))]
    _edit_zarray(store, array, filters=[{"id": "pickle"}])
    return Damage("pickle-filter", f"{array}: pickle filter", f"{array}: codec 'pickle'")


def unknown_compressor(store: Path, rng: np.random.Generator) -> Damage:
    array = ("data/t", "data/rgb", "meta/peg")[int(rng.integers(3))]
    codec = [{"id": "zlib", "level": 1}, {"id": "lz4", "acceleration": 1}][int(rng.integers(2))]
    _edit_zarray(store, array, compressor=codec)
    return Damage(
        "unknown-compressor", f"{array}: {codec['id']}", f"{array}: codec {codec['id']!r}"
    )


def other_blosc(store: Path, rng: np.random.Generator) -> Damage:
    """A Blosc compressor, but not one this project writes."""
    comp = {"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 1, "blocksize": 0}
    _edit_zarray(store, "data/rgb", compressor=comp)
    return Damage("other-blosc", "data/rgb: blosc lz4", "data/rgb: codec 'blosc'")


def garbled_zarray(store: Path, rng: np.random.Generator) -> Damage:
    spec_file = store / "data" / "encoder_xy" / ".zarray"
    raw = spec_file.read_bytes()
    spec_file.write_bytes(raw[: int(rng.integers(0, len(raw) - 1))])
    return Damage("garbled-zarray", "data/encoder_xy/.zarray truncated", "data/encoder_xy")


def deleted_array(store: Path, rng: np.random.Generator) -> Damage:
    shutil.rmtree(store / "data" / "roll")
    return Damage("deleted-array", "data/roll removed", "missing data/roll")


DAMAGES: dict[str, Callable[[Path, np.random.Generator], Damage]] = {
    "truncate-zero": _truncate_at("zero"),
    "truncate-header": _truncate_at("header"),
    "truncate-after-header": _truncate_at("after-header"),
    "truncate-mid": _truncate_at("mid"),
    "truncate-last-byte": _truncate_at("last-byte"),
    "zeros-chunk": _same_length("zeros"),
    "random-chunk": _same_length("random"),
    "larger-header": larger_header,
    "flipped-body": flipped_body,
    "missing-chunk": missing_chunk,
    "truncate-meta": truncated_meta_chunk,
    "peg-99": _peg(99),
    "peg-minus-5": _peg(-5),
    "swapped-subtask": swapped_subtask,
    "nan-peg-px": nan_peg_px,
    "altered-data": altered_data,
    "pickle-filter": pickle_filter,
    "unknown-compressor": unknown_compressor,
    "other-blosc": other_blosc,
    "garbled-zarray": garbled_zarray,
    "deleted-array": deleted_array,
}
"""Every kind of damage, by name. An empty ``expect`` means: any error naming a chunk file."""

LOCK_CONTENTS: dict[str, bytes] = {
    "empty": b"",
    "whitespace": b" \n",
    "bad-json": b'{"pid": 12',
    "pid-null": b'{"pid": null, "host": "h"}',
    "pid-str": b'{"pid": "abc", "host": "h"}',
    "pid-negative": b'{"pid": -3, "host": "h"}',
    "pid-huge": b'{"pid": 123456789012345678901234567890, "host": "h"}',
    "no-pid": b'{"host": "h", "since": 1.0}',
    "no-host": b'{"pid": 1}',
    "list": b"[1, 2, 3]",
    "binary": bytes(range(256)),
}
"""Lock-file contents no writer of ours wrote."""


def write_lock(store: Path, content: bytes) -> Path:
    """Put ``content`` in the store's lock file (beside it); returns the lock file's path."""
    path = Path(store).with_name(Path(store).name + ".lock")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, content)
    finally:
        os.close(fd)
    return path


@contextlib.contextmanager
def writes_fail_under(root: Path, code: int) -> Iterator[None]:
    """While open, every file opened for writing under ``root`` fails with ``code`` (``EROFS``:
    a read-only mount, which refuses root too; ``ENOSPC``: a full disk), through both
    ``os.open`` and ``builtins.open`` (zarr's local store uses the latter)."""
    real_os_open, real_open = os.open, builtins.open
    prefix = str(Path(root).resolve()) + os.sep

    def under(p) -> bool:
        try:
            return str(Path(os.fsdecode(p)).resolve()).startswith(prefix)
        except (TypeError, ValueError):
            return False

    def os_open(path, flags, *a, **k):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and under(path):
            raise OSError(code, os.strerror(code), str(path))
        return real_os_open(path, flags, *a, **k)

    def b_open(file, mode="r", *a, **k):
        if isinstance(file, (str, bytes, os.PathLike)) and set(mode) & set("wax+") and under(file):
            raise OSError(code, os.strerror(code), str(file))
        return real_open(file, mode, *a, **k)

    os.open, builtins.open = os_open, b_open
    try:
        yield
    finally:
        os.open, builtins.open = real_os_open, real_open


@contextlib.contextmanager
def image_chunks_hit_a_full_disk() -> Iterator[None]:
    """While open, zarr's local store fails every write of an image chunk (``data/rgb``) with
    ENOSPC, as a disk that filled up mid-episode does; the metadata still writes."""
    import zarr.storage._local as local

    real_put = local._put

    def full(path, value, exclusive=False):
        if "/data/rgb/" in str(path) and not str(path).endswith(".zarray"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real_put(path, value, exclusive)

    local._put = full
    try:
        yield
    finally:
        local._put = real_put
