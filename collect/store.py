"""The demo store: a Zarr (format 2) directory in the replay-buffer layout. Reader and writer.

This is the only module of the project that imports zarr. The layout (see ``docs/FORMAT.md``)::

    STORE/                      zarr format 2 group, root attrs: layout, version, fps, units,
      data/<key>                camera, producer; per-frame arrays, all episodes concatenated
      meta/episode_ends         int64 (E,), cumulative frame count after each episode
      meta/<key>                one row per episode: subtask, peg, peg_px, ..., digest, row_digest
    STORE.lock                  beside the store: the writer's lock (pid, host)

Crash safety: a writer buffers an episode in memory and commits it data first, then the episode
metadata, then ``meta/episode_ends`` last; ``episode_ends`` is the commit record. A killed writer
leaves arrays longer than what ``episode_ends`` commits; readers ignore that torn tail and the next
writer trims it. Each chunk file is replaced atomically by zarr's LocalStore (zarr >= 3.1.3).

Hostile input: every ``.zarray`` is read as JSON and its codecs checked against an allow-list
(the two Blosc zstd compressors written here, vlen-utf8 on strings) before zarr builds any codec;
every chunk's Blosc header is checked against its file before it is decoded, so no decompressor
sees a short buffer; meta rows are range-checked and (format v2) digested, and the reader checks
an episode's digests when it reads it. See docs/FORMAT.md.

Special files: nothing that is not a regular file is ever read. A FIFO, device or socket in place
of zarr metadata (``.zarray``, ``.zattrs``, ``.zgroup``, ...) makes the store unreadable with an
error naming it, one in place of a chunk file is that chunk's damage (naming the key), and a
writer refuses a store holding any special file, before it records anything. Metadata larger
than `MAX_METADATA_BYTES` is refused too.

Failures while writing: a store the writer cannot write into (read-only, wrong permissions) is
refused when it is opened, before an episode is recorded; a commit that fails (a full disk, an
I/O error) raises one `StoreError` line naming the store and the cause, and leaves the committed
episodes as they were (the torn tail is trimmed by the next writer). Frames with non-finite
float fields (NaN or infinite poses, times) are refused by `DemoWriter.add_frame`.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import math
import os
import shutil
import socket
import stat
import struct
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr
from zarr.storage import LocalStore

from collect.files import IrregularFile, open_regular
from collect.lock import WriterLock, lock_path, read_holder
from collect.schema import (
    DATA_FIELDS,
    DEFAULT_UNITS,
    ENDS_FILL,
    LAYOUT,
    META_FIELDS,
    VERSION,
    EpisodeError,
    StoreError,
    StoreLockedError,
    canonical_json,
    coerce_meta,
    episode_digest,
    meta_fields,
    meta_row_digest,
    meta_row_problems,
    validate_attrs,
)
from deploy.core.files import MAX_CONFIG_BYTES, file_kind

__all__ = [
    "DemoReader",
    "DemoWriter",
    "Episode",
    "EpisodeError",
    "StoreError",
    "StoreLockedError",
    "CheckReport",
    "check_store",
    "store_size_bytes",
]

log = logging.getLogger(__name__)

RGB_CODEC = numcodecs.Blosc(cname="zstd", clevel=1, shuffle=numcodecs.Blosc.BITSHUFFLE)
"""Images: zstd level 1 with bitshuffle, one frame per chunk (measured: docs/FORMAT.md)."""
NUMERIC_CODEC = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)
"""Everything else: tiny arrays, byte shuffle groups the float exponents."""
DATA_CHUNK_ROWS = 4096  # frames per chunk for non-image data arrays
META_CHUNK_ROWS = 1024  # episodes per chunk for meta arrays
CAMERA_KEYS = ("fps", "units", "camera")  # attrs a resuming writer must agree with

ALLOWED_COMPRESSORS = (RGB_CODEC.get_config(), NUMERIC_CODEC.get_config())
"""The only compressors a store may declare: exactly the two this module writes."""
STRING_FILTERS = [{"id": "vlen-utf8"}]
"""The only filter list allowed, and only on string (``|O``) arrays; other arrays have none."""
BLOSC_HEADER_BYTES = 16
_BLOSC_MEMCPYED = 0x02  # header flag: the block data is stored uncompressed
_BLOSC_ZSTD = 4  # header flags >> 5: the compressor format of zstd
_MISSING = "is missing"
ZARR_METADATA = (".zarray", ".zattrs", ".zgroup", ".zmetadata", "zarr.json")
"""File names zarr reads as metadata (format 2 and 3)."""
MAX_METADATA_BYTES = MAX_CONFIG_BYTES
"""Largest zarr metadata file read (a real one is a few hundred bytes)."""


@dataclass(frozen=True)
class Episode:
    """One committed demonstration: its metadata row and its per-frame arrays."""

    meta: dict[str, Any]
    data: dict[str, np.ndarray]

    @property
    def num_frames(self) -> int:
        return len(next(iter(self.data.values()))) if self.data else 0


@dataclass
class CheckReport:
    """What `check_store` found: errors make the store unusable, warnings are recoverable."""

    path: Path
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    num_episodes: int = 0
    num_frames: int = 0

    @property
    def ok(self) -> bool:
        return not self.errors


# ----------------------------------------------------------------------------------------------
# Opening and inspecting


def _open_root(path: Path, *, writable: bool) -> zarr.Group:
    """Open the root group of an existing store, or raise StoreError saying why not."""
    if not path.is_dir():
        raise StoreError(f"{path}: no such demo store (not a directory)")
    if (path / "zarr.json").exists():
        raise StoreError(f"{path}: zarr format 3 store; {LAYOUT} v{VERSION} is zarr format 2")
    if not (path / ".zgroup").exists():
        raise StoreError(f"{path}: not a zarr format 2 group (no .zgroup)")
    problems = [  # before zarr opens any of them: a FIFO would block it
        f"{rel} {why}"
        for rel, why in _special_entries(path)
        if rel.rsplit("/", 1)[-1] in ZARR_METADATA
    ]
    problems = problems or _codec_problems(path)  # before zarr instantiates any codec
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise StoreError(f"{path}: {problems[0]}{more}")
    store = LocalStore(path, read_only=not writable)
    mode = "r+" if writable else "r"
    return zarr.open_group(store, mode=mode, zarr_format=2, use_consolidated=False)


def _special_entries(path: Path) -> Iterator[tuple[str, str]]:
    """(path relative to the store, what is wrong) for every entry under ``path`` that is
    neither a directory nor a regular file (a FIFO, device, socket, dangling link), and for every
    zarr metadata file larger than `MAX_METADATA_BYTES`. Reads no file; links are not followed
    into directories."""
    stack = [path]
    while stack:
        folder = stack.pop()
        try:
            entries = list(os.scandir(folder))
        except OSError:
            continue  # vanished, or unreadable: the checks that need it report it
        for entry in entries:
            rel = Path(entry.path).relative_to(path).as_posix()
            try:
                if entry.is_dir(follow_symlinks=False):
                    stack.append(Path(entry.path))
                    continue
                st = entry.stat()  # follows a link: what zarr would open
            except FileNotFoundError:
                yield rel, "is a dangling symbolic link"
                continue
            except OSError as e:
                yield rel, f"cannot be examined ({e.strerror})"
                continue
            if stat.S_ISDIR(st.st_mode):
                continue
            if not stat.S_ISREG(st.st_mode):
                yield rel, f"is {file_kind(st.st_mode)}, not a regular file"
            elif entry.name in ZARR_METADATA and st.st_size > MAX_METADATA_BYTES:
                yield rel, f"is {st.st_size} bytes, more than zarr metadata can be"


def _codec_problems(path: Path) -> list[str]:
    """Arrays whose ``.zarray`` declares a codec outside the allow-list (see docs/FORMAT.md).

    Read as plain JSON so that zarr never instantiates a codec we do not trust (a pickle filter
    runs code when it decodes).
    """
    problems = []
    for spec_file in sorted(path.rglob(".zarray")):
        name = spec_file.parent.relative_to(path).as_posix()
        try:
            spec = json.loads(_read_small(spec_file))
        except (OSError, ValueError) as e:
            problems.append(f"{name}/.zarray is not readable JSON ({e})")
            continue
        if not isinstance(spec, dict):
            problems.append(f"{name}/.zarray is not a JSON object")
            continue
        problems += _array_codec_problems(name, spec)
    return problems


def _read_small(file: Path) -> bytes:
    """A metadata file's bytes: regular files only, at most `MAX_METADATA_BYTES`."""
    fd = open_regular(file)
    with os.fdopen(fd, "rb") as f:
        data = f.read(MAX_METADATA_BYTES + 1)
    if len(data) > MAX_METADATA_BYTES:
        raise ValueError(f"more than {MAX_METADATA_BYTES} bytes")
    return data


def _array_codec_problems(name: str, spec: dict[str, Any]) -> list[str]:
    allowed = (
        "a demo store uses only Blosc zstd as written by collect.store, and vlen-utf8 for strings"
    )
    problems = []
    filters = spec.get("filters") or []
    strings = spec.get("dtype") == "|O"
    if filters != (STRING_FILTERS if strings else []):
        listed = filters if isinstance(filters, list) else [filters]
        ids = [f.get("id") if isinstance(f, dict) else f for f in listed]
        bad = [i for i in ids if not (strings and i == "vlen-utf8")] or ids
        what = f"codec {bad[0]!r} (filter)" if bad else "a string array without vlen-utf8"
        problems.append(f"{name}: {what} is not allowed; {allowed}")
    comp = spec.get("compressor")
    if comp not in ALLOWED_COMPRESSORS:
        if isinstance(comp, dict):
            detail = ", ".join(f"{k}={v!r}" for k, v in comp.items() if k != "id")
            what = f"codec {comp.get('id')!r} ({detail})" if detail else f"codec {comp.get('id')!r}"
        else:
            what = f"compressor {comp!r}"
        problems.append(f"{name}: {what} is not allowed; {allowed}")
    return problems


def _chunk_keys(arr: zarr.Array, start: int, stop: int) -> Iterator[tuple[int, str]]:
    """(chunk row index, chunk file name) of every chunk holding rows [start, stop) of ``arr``."""
    if stop <= start:
        return
    sep = arr.metadata.dimension_separator
    c0 = arr.chunks[0]
    rest = [range(-(-s // c)) for s, c in zip(arr.shape[1:], arr.chunks[1:], strict=True)]
    for i in range(start // c0, (stop - 1) // c0 + 1):
        for r in product(*rest):
            yield i, sep.join(str(j) for j in (i, *r))


def _blosc_problem(file: Path, expected_nbytes: int | None) -> str | None:
    """What is wrong with a Blosc chunk file, judged from its header alone; None if sound.

    The header states the chunk's compressed size (which must be the file's size), its decoded
    size (which must fill one chunk of the array) and, unless stored uncompressed, the offsets of
    its blocks (which must lie inside the file). Blosc trusts all of these when it decodes, so a
    short or overwritten file is refused here instead of read past its end.
    """
    try:
        with os.fdopen(open_regular(file), "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(BLOSC_HEADER_BYTES)
            if size < BLOSC_HEADER_BYTES:
                return f"is {size} bytes, shorter than a Blosc header ({BLOSC_HEADER_BYTES} bytes)"
            flags = head[2]
            nbytes, blocksize, cbytes = struct.unpack("<III", head[4:16])
            if cbytes != size:
                return (
                    f"is {size} bytes but its Blosc header says {cbytes} (truncated or overwritten)"
                )
            if expected_nbytes is not None and nbytes != expected_nbytes:
                return (
                    f"decodes to {nbytes} bytes by its Blosc header, but a chunk of this array"
                    f" holds {expected_nbytes}"
                )
            if flags & _BLOSC_MEMCPYED:
                ok = cbytes == nbytes + BLOSC_HEADER_BYTES
                return None if ok else "has an inconsistent Blosc header (stored size)"
            if flags >> 5 != _BLOSC_ZSTD or blocksize == 0 or blocksize > max(nbytes, 1):
                return "has an inconsistent Blosc header (codec or block size)"
            nblocks = -(-nbytes // blocksize)
            first = BLOSC_HEADER_BYTES + 4 * nblocks
            if first > cbytes:
                return "has an inconsistent Blosc header (more blocks than bytes)"
            starts = struct.unpack(f"<{nblocks}i", f.read(4 * nblocks))
    except FileNotFoundError:
        return _MISSING
    except IrregularFile as e:
        return f"is {e.kind}, not a regular file"
    except OSError as e:
        return f"cannot be read ({e.strerror})"
    if any(not first <= b < cbytes for b in starts):
        return "has an inconsistent Blosc header (a block starts outside the file)"
    return None


def _read_rows(
    path: Path, name: str, arr: zarr.Array, start: int, stop: int, *, missing_ok: bool = False
) -> np.ndarray:
    """Rows [start, stop) of ``arr`` (at ``path/name``), each chunk's header checked first.

    Raises StoreError naming the chunk file when one is unsound (or missing, unless
    ``missing_ok``: zarr then reads the fill value).
    """
    _check_chunk_files(path, name, arr, start, stop, missing_ok=missing_ok)
    try:
        return np.asarray(arr[start:stop])
    except Exception as e:  # the header was sound but the compressed stream is not
        raise StoreError(f"{name} rows {start}..{stop - 1}: {type(e).__name__}: {e}") from e


def _check_chunk_files(
    path: Path, name: str, arr: zarr.Array, start: int, stop: int, *, missing_ok: bool = False
) -> None:
    """Raise StoreError naming the first unsound chunk file of rows [start, stop)."""
    for problem in _unsound_chunks(path, name, arr, start, stop, missing_ok=missing_ok):
        raise StoreError(problem)


def _unsound_chunks(
    path: Path, name: str, arr: zarr.Array, start: int, stop: int, *, missing_ok: bool
) -> Iterator[str]:
    """'chunk file <name>/<key> <problem>' for each unsound chunk file of rows [start, stop)."""
    strings = arr.dtype.kind in "OT"
    expected = None if strings else math.prod(arr.chunks) * arr.dtype.itemsize
    folder = path / name
    for _, key in _chunk_keys(arr, start, stop):
        problem = _blosc_problem(folder / key, expected)
        if problem is not None and not (missing_ok and problem == _MISSING):
            yield f"chunk file {name}/{key} {problem}"


def _header_scan(insp: _Inspection, path: Path) -> list[str]:
    """One line per array with unsound chunk headers in its committed rows (reads no data).

    Missing chunk files are left to `_missing_chunks`, which reports them already.
    """
    arrays = [(f"data/{k}", a, insp.num_frames) for k, a in sorted(insp.data.items())]
    arrays += [(f"meta/{k}", a, insp.num_episodes) for k, a in sorted(insp.meta.items())]
    problems = []
    for name, arr, rows in arrays:
        bad = list(_unsound_chunks(path, name, arr, 0, rows, missing_ok=True))
        if bad:
            more = f" (and {len(bad) - 1} more chunk file(s) of {name})" if len(bad) > 1 else ""
            problems.append(f"{bad[0]}{more}")
    return problems


@dataclass
class _Inspection:
    """The state of a store read from its metadata: what is committed, what is torn."""

    attrs: dict[str, Any]
    ends: np.ndarray  # committed episode_ends
    data: dict[str, zarr.Array]
    meta: dict[str, zarr.Array]
    ends_array: zarr.Array | None
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    torn: bool = False  # something beyond the committed region needs trimming

    @property
    def num_episodes(self) -> int:
        return len(self.ends)

    @property
    def num_frames(self) -> int:
        return int(self.ends[-1]) if len(self.ends) else 0


def _arrays(group: zarr.Group, name: str) -> dict[str, zarr.Array]:
    if name not in group:
        return {}
    sub = group[name]
    if not isinstance(sub, zarr.Group):
        return {}
    return {k: a for k, a in sub.arrays()}


def _inspect(root: zarr.Group, path: Path, *, check_chunks: bool = True) -> _Inspection:
    """Check every metadata-level invariant; never reads image data."""
    attrs = dict(root.attrs)
    insp = _Inspection(attrs, np.zeros(0, np.int64), {}, {}, None)
    insp.errors += validate_attrs(attrs)
    if insp.errors:
        return insp  # wrong layout or version: nothing else can be trusted
    # The commit record first: arrays listed after it can only be longer (a concurrent writer
    # appends data before ends), which reads as a torn tail, never as a truncation.
    try:
        ends_arr = root["meta/episode_ends"]
    except KeyError:
        ends_arr = None
    if not isinstance(ends_arr, zarr.Array):
        insp.errors.append("missing meta/episode_ends (the commit record)")
        return insp
    insp.ends_array = ends_arr
    if ends_arr.ndim != 1 or ends_arr.dtype != np.int64:
        insp.errors.append(
            f"meta/episode_ends must be int64 1-D, is {ends_arr.dtype} {ends_arr.shape}"
        )
        return insp
    try:
        ends = _read_rows(
            path, "meta/episode_ends", ends_arr, 0, ends_arr.shape[0], missing_ok=True
        )
    except StoreError as e:
        insp.errors.append(f"meta/episode_ends cannot be decoded: {e}")
        return insp
    ends = ends.astype(np.int64)
    if len(ends) and ends[-1] == ENDS_FILL:
        insp.warnings.append("torn commit: the last meta/episode_ends entry was never written")
        insp.torn = True
        ends = ends[:-1]
    if check_chunks:
        insp.errors += _missing_chunks(path, "meta/episode_ends", ends_arr, len(ends))
        if insp.errors:
            return insp
    bad = np.flatnonzero(np.diff(np.concatenate([[0], ends])) <= 0)
    if len(bad):
        i = int(bad[0])
        prev = int(ends[i - 1]) if i else 0
        insp.errors.append(
            f"non-monotonic meta/episode_ends at episode {i}: {int(ends[i])} after {prev}"
            " (ends must be strictly increasing)"
        )
        return insp
    insp.ends = ends
    insp.meta = {k: a for k, a in _arrays(root, "meta").items() if k != "episode_ends"}
    insp.data = _arrays(root, "data")
    _check_meta(insp, path, check_chunks)
    _check_data(insp, path, check_chunks)
    partial = [p for p in path.rglob("*.partial")]
    if partial:
        insp.warnings.append(f"{len(partial)} leftover temporary file(s) from an interrupted write")
        insp.torn = True
    return insp


def _check_meta(insp: _Inspection, path: Path, check_chunks: bool) -> None:
    n = insp.num_episodes
    for key in meta_fields(insp.attrs["version"]):
        spec = META_FIELDS[key]
        arr = insp.meta.get(key)
        if arr is None:
            insp.errors.append(f"missing meta/{key} ({spec.doc})")
            continue
        if arr.shape[1:] != spec.shape:
            insp.errors.append(f"meta/{key} rows have shape {arr.shape[1:]}, expected {spec.shape}")
    for key, arr in insp.meta.items():
        if arr.shape[0] < n:
            insp.errors.append(
                f"inconsistent lengths: meta/{key} has {arr.shape[0]} rows but"
                f" meta/episode_ends commits {n} episodes"
            )
        elif arr.shape[0] > n:
            insp.torn = True
            insp.warnings.append(f"torn tail: meta/{key} has {arr.shape[0] - n} uncommitted row(s)")
        if check_chunks and arr.shape[0] >= n:
            insp.errors += _missing_chunks(path, f"meta/{key}", arr, n)


def _check_data(insp: _Inspection, path: Path, check_chunks: bool) -> None:
    total, n = insp.num_frames, insp.num_episodes
    if n:
        for key, spec in DATA_FIELDS.items():
            if spec.required and key not in insp.data:
                insp.errors.append(f"missing data/{key} ({spec.doc})")
    cam = insp.attrs.get("camera", {})
    for key, arr in insp.data.items():
        spec = DATA_FIELDS.get(key)
        if spec is not None:
            if arr.dtype != np.dtype(spec.dtype):
                insp.errors.append(f"data/{key} has dtype {arr.dtype}, expected {spec.dtype}")
            if len(arr.shape[1:]) != len(spec.shape) or any(
                s is not None and s != a for s, a in zip(spec.shape, arr.shape[1:], strict=False)
            ):
                insp.errors.append(
                    f"data/{key} rows have shape {arr.shape[1:]}, expected {spec.shape}"
                )
        if (
            key == "rgb"
            and arr.ndim == 4
            and arr.shape[1:3] != (cam.get("height"), cam.get("width"))
        ):
            insp.errors.append(
                f"data/rgb frames are {arr.shape[2]}x{arr.shape[1]} but root attr camera says"
                f" {cam.get('width')}x{cam.get('height')}"
            )
        if arr.shape[0] < total:
            insp.errors.append(
                f"truncated array: data/{key} has {arr.shape[0]} frames but meta/episode_ends"
                f" commits {total}"
            )
            continue
        if arr.shape[0] > total:
            insp.torn = True
            insp.warnings.append(
                f"torn tail: data/{key} has {arr.shape[0] - total} uncommitted frame(s)"
                " (an interrupted episode; the next writer trims it)"
            )
        if check_chunks:
            insp.errors += _missing_chunks(path, f"data/{key}", arr, total)


def _missing_chunks(path: Path, name: str, arr: zarr.Array, rows: int) -> list[str]:
    """Chunk files that must exist for the first ``rows`` rows of ``arr`` but do not."""
    sep = arr.metadata.dimension_separator
    folder = path / name
    present = set(os.listdir(folder)) if folder.is_dir() else set()
    missing = sorted(
        {
            i
            for i, key in _chunk_keys(arr, 0, rows)
            if not (key in present if sep == "." else (folder / key).exists())
        }
    )
    if not missing:
        return []
    first = missing[0] * arr.chunks[0]
    return [
        f"truncated array: {name} is missing {len(missing)} chunk file(s) of committed rows"
        f" (first at row {first})"
    ]


def check_store(
    path: str | os.PathLike[str],
    *,
    deep: bool = True,
    on_episode: Callable[[int, int], None] | None = None,
) -> CheckReport:
    """Check every invariant of a store; with ``deep`` also decode all data and check digests.

    Without ``deep`` it still reads every chunk's Blosc header (not its data) and the meta rows.
    ``on_episode(i, n)`` is called after each decoded episode of the deep check (progress).

    Never raises on a damaged store: the problems are in the report.
    """
    path = Path(path)
    report = CheckReport(path)
    try:
        root = _open_root(path, writable=False)
        insp = _inspect(root, path)
    except StoreError as e:
        report.errors.append(str(e))
        return report
    except Exception as e:  # a metadata file that zarr itself cannot parse
        report.errors.append(f"{path}: unreadable zarr metadata ({type(e).__name__}: {e})")
        return report
    report.errors += insp.errors
    report.warnings += insp.warnings
    report.num_episodes, report.num_frames = insp.num_episodes, insp.num_frames
    if not report.errors:
        report.errors += _header_scan(insp, path)
    said = " ".join(report.errors)
    report.warnings += [  # beyond the committed rows: harmless to readers, refused by a writer
        f"{rel} {why}; a writer refuses this store until it is removed"
        for rel, why in _special_entries(path)
        if rel not in said
    ]
    holder = read_holder(path)
    if holder and holder.get("problem"):
        report.warnings.append(
            f"lock file {lock_path(path)} is malformed ({holder['problem']}); remove it if no"
            " recorder is running"
        )
    elif holder and holder["held"]:
        report.warnings.append(
            f"open for writing by pid {holder.get('pid')} on {holder.get('host')}"
        )
    if insp.errors:
        return report
    try:
        reader = DemoReader(path, _inspection=insp)
    except StoreError as e:
        report.errors.append(str(e))
        return report
    if reader.version < 2:
        report.warnings.append(f"meta rows not digested (format v{reader.version})")
    bad = reader.bad_meta_rows()
    report.errors += [str(EpisodeError(i, reason)) for i, reason in bad.items()]
    if not deep:
        return report
    for i in range(len(reader)):
        if i in bad:
            continue
        try:
            ep = reader.episode(i)  # checks the data digest
        except StoreError as e:
            report.errors.append(str(e))
            continue
        finally:
            if on_episode is not None:
                on_episode(i, len(reader))
        report.errors += _episode_problems(i, ep)
    return report


def _episode_problems(i: int, ep: Episode) -> list[str]:
    """What the digests cannot catch: a digest-true episode that makes no physical sense."""
    problems = []
    t = ep.data.get("t")
    if t is not None and len(t) > 1 and not (np.diff(t) >= 0).all():
        problems.append(f"episode {i}: timestamps go backwards")
    for key in ("encoder_xy", "roll", "t"):
        if key in ep.data and not np.isfinite(ep.data[key]).all():
            problems.append(f"episode {i}: data/{key} has non-finite values")
    return problems


def store_size_bytes(path: str | os.PathLike[str]) -> int:
    """Bytes of all files under the store directory."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def _fingerprint(attrs: Mapping[str, Any], ends: np.ndarray, meta: Mapping[str, list[Any]]) -> str:
    """Hash of attrs, episode_ends and every meta row (whose digests cover the frame data)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(canonical_json(dict(attrs)).encode())
    h.update(np.ascontiguousarray(ends, dtype="<i8").tobytes())
    for key in sorted(meta):
        h.update(key.encode())
        h.update(canonical_json(list(meta[key])).encode())
    return h.hexdigest()


def _column(path: Path, key: str, arr: zarr.Array, n: int) -> list[Any]:
    """The first ``n`` rows of the meta array ``meta/<key>`` as plain Python values."""
    return _read_rows(path, f"meta/{key}", arr, 0, n).tolist() if n else []


def _counts(meta: Mapping[str, list[Any]], accepted_only: bool) -> dict[tuple[str, int], int]:
    rows = zip(meta.get("subtask", []), meta.get("peg", []), meta.get("accepted", []), strict=True)
    return dict(Counter((s, int(p)) for s, p, a in rows if a or not accepted_only))


# ----------------------------------------------------------------------------------------------
# Reader


class DemoReader:
    """Read-only view of the committed episodes of a store. Validates the layout on open.

    Raises `StoreError` naming the problem when the store is damaged (truncated array, missing
    ``episode_ends``, wrong version, inconsistent lengths, non-monotonic ends, a codec outside
    the allow-list, an undecodable meta chunk). A torn tail from an interrupted writer is not
    damage: it is ignored, with a warning in the log.

    A damaged episode leaves the others readable: `episode` raises `EpisodeError` (its index and
    reason) when the episode's meta row is out of range, when (``verify_digests``, the default)
    its meta row or data do not match their digests, or when one of its chunks is unsound. Every
    chunk's Blosc header is checked against its file before it is decoded.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        verify_digests: bool = True,
        _inspection: _Inspection | None = None,
    ):
        self.path = Path(path)
        self.verify_digests = verify_digests
        if _inspection is None:
            try:
                root = _open_root(self.path, writable=False)
                _inspection = _inspect(root, self.path)
            except StoreError:
                raise
            except Exception as e:
                raise StoreError(f"{self.path}: unreadable zarr metadata ({e})") from e
        insp = _inspection
        if insp.errors:
            more = f" (and {len(insp.errors) - 1} more problem(s))" if len(insp.errors) > 1 else ""
            raise StoreError(f"{self.path}: {insp.errors[0]}{more}")
        if insp.warnings:
            more = f" (+{len(insp.warnings) - 1} more)" if len(insp.warnings) > 1 else ""
            log.warning("%s: %s%s", self.path, insp.warnings[0], more)
            for w in insp.warnings[1:]:
                log.debug("%s: %s", self.path, w)
        self._insp = insp
        self.attrs: dict[str, Any] = insp.attrs
        self.version: int = int(insp.attrs["version"])
        self.episode_ends: np.ndarray = insp.ends.copy()
        n = insp.num_episodes
        try:
            self._meta = {k: _column(self.path, k, a, n) for k, a in insp.meta.items()}
        except StoreError as e:
            raise StoreError(f"{self.path}: meta rows cannot be decoded: {e}") from e
        self._bad = {i: r for i in range(n) if (r := self._meta_row_problem(i))}

    def _meta_row_problem(self, i: int) -> str | None:
        row = {k: v[i] for k, v in self._meta.items()}
        problems = [f"bad meta row: {p}" for p in meta_row_problems(row)]
        if self.verify_digests and self.version >= 2 and meta_row_digest(row) != row["row_digest"]:
            problems.append("meta row does not match its row_digest (altered or corrupt)")
        return "; ".join(problems) or None

    def bad_meta_rows(self) -> dict[int, str]:
        """Episodes whose meta row is out of range or fails its digest: index -> reason."""
        return dict(self._bad)

    def __len__(self) -> int:
        return len(self.episode_ends)

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self.episode(i)

    def __enter__(self) -> DemoReader:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1]) if len(self) else 0

    @property
    def data_keys(self) -> tuple[str, ...]:
        return tuple(sorted(self._insp.data))

    @property
    def meta(self) -> dict[str, list[Any]]:
        """Per-episode metadata columns (committed episodes only)."""
        return {k: list(v) for k, v in self._meta.items()}

    def episode_slice(self, i: int) -> slice:
        """Frame range of episode ``i`` in the concatenated ``data`` arrays."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"episode {i} out of range ({len(self)} episodes)")
        i %= len(self)
        start = int(self.episode_ends[i - 1]) if i else 0
        return slice(start, int(self.episode_ends[i]))

    def episode_meta(self, i: int) -> dict[str, Any]:
        """Metadata of episode ``i`` (no frame data is read)."""
        s = self.episode_slice(i)
        i %= len(self)
        row = {k: v[i] for k, v in self._meta.items()}
        row["index"], row["num_frames"] = i, s.stop - s.start
        return row

    def episode(self, i: int, keys: tuple[str, ...] | list[str] | None = None) -> Episode:
        """Episode ``i``; ``keys`` limits which data arrays are read (e.g. skip ``rgb``).

        Raises `EpisodeError` when the episode is unusable (see the class docstring). The data
        digest covers all keys, so it is checked only when all of them are read.
        """
        s = self.episode_slice(i)
        meta = self.episode_meta(i)
        i = meta["index"]
        if i in self._bad:
            raise EpisodeError(i, self._bad[i])
        data = {}
        for key in self.data_keys if keys is None else keys:
            if key not in self._insp.data:
                raise KeyError(f"no data/{key} in {self.path} (have {list(self.data_keys)})")
            try:
                data[key] = _read_rows(
                    self.path, f"data/{key}", self._insp.data[key], s.start, s.stop
                )
            except StoreError as e:
                raise EpisodeError(
                    i, f"data/{key} frames {s.start}..{s.stop - 1} cannot be decoded: {e}"
                ) from e
        whole = set(data) == set(self.data_keys)
        if self.verify_digests and whole and episode_digest(data) != meta.get("digest"):
            raise EpisodeError(i, "data does not match its digest (altered or corrupt)")
        return Episode(meta, data)

    def column(self, key: str) -> np.ndarray:
        """A whole data array over all committed frames (avoid for ``rgb``: it is large)."""
        return _read_rows(self.path, f"data/{key}", self._insp.data[key], 0, self.num_frames)

    def counts(self, accepted_only: bool = True) -> dict[tuple[str, int], int]:
        """Number of episodes per (subtask, peg)."""
        return _counts(self._meta, accepted_only)

    def fingerprint(self) -> str:
        """Stable hash of the committed content: attrs, episode_ends, metadata and data digests."""
        return _fingerprint(self.attrs, self.episode_ends, self._meta)

    def array_info(self) -> dict[str, dict[str, Any]]:
        """dtype, row shape, chunks and compressor of each data array."""
        out = {}
        for key, arr in sorted(self._insp.data.items()):
            comp = arr.compressors[0].get_config() if arr.compressors else None
            out[key] = {
                "dtype": str(arr.dtype),
                "row_shape": list(arr.shape[1:]),
                "chunks": list(arr.chunks),
                "compressor": comp,
            }
        return out


# ----------------------------------------------------------------------------------------------
# Writer


def _producer_defaults() -> dict[str, Any]:
    try:
        from importlib.metadata import version

        ours = version("ivs")
    except Exception:
        ours = "unknown"
    return {
        "tool": "ivs-collect",
        "version": ours,
        "host": socket.gethostname(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "zarr": zarr.__version__,
    }


def _create(path: Path, attrs: Mapping[str, Any] | None) -> None:
    """Create an empty store atomically: build it in a temp dir, then rename into place.

    Called holding the store's lock, so no other writer races us.
    """
    if attrs is None:
        raise StoreError(f"{path}: no such demo store; pass attrs to create one")
    full = {
        "units": dict(DEFAULT_UNITS),
        **dict(attrs),
        "layout": LAYOUT,
        "version": VERSION,
        "producer": {**_producer_defaults(), **dict(attrs.get("producer", {}))},
    }
    full = _plain(full)
    problems = validate_attrs(full)
    if problems:
        raise StoreError(f"cannot create {path}: " + "; ".join(problems))
    for stale in path.parent.glob(f".{path.name}.*.creating"):  # a creator killed earlier
        shutil.rmtree(stale, ignore_errors=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.creating")
    try:
        root = zarr.open_group(LocalStore(tmp), mode="w-", zarr_format=2)
        root.attrs.update(full)
        data, meta = root.create_group("data"), root.create_group("meta")
        del data  # data arrays are created by the first commit, from the frames' shapes
        meta.create_array(
            "episode_ends", shape=(0,), chunks=(META_CHUNK_ROWS,), dtype="int64",
            fill_value=ENDS_FILL, compressors=NUMERIC_CODEC,
        )  # fmt: skip
        for key, spec in META_FIELDS.items():
            dtype = str if spec.dtype == "str" else spec.dtype
            meta.create_array(
                key, shape=(0, *spec.shape), chunks=(META_CHUNK_ROWS, *spec.shape), dtype=dtype,
                compressors=NUMERIC_CODEC,
            )  # fmt: skip
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_dir() and not any(path.iterdir()):
            path.rmdir()
        os.rename(tmp, path)
    except OSError as e:
        raise StoreError(f"cannot create {path}: {e}") from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("created demo store %s", path)


def _plain(obj: Any) -> Any:
    """attrs as JSON-native types (numpy arrays and scalars to lists and numbers)."""
    import json

    return json.loads(canonical_json(obj))


def _writing_empty_chunks(arr: zarr.Array) -> zarr.Array:
    """``arr`` as an array that writes a chunk even when it holds only the fill value.

    A frame of zeros (a black image, a pose at the origin) must still land as a chunk file: the
    store's checks read a missing chunk file as damage. zarr 3.1.6 has
    ``Array.with_config``; zarr 3.1.3-3.1.5 take the setting from the global config when an
    array is opened, so the array is reopened under it there.
    """
    if hasattr(arr, "with_config"):
        return arr.with_config({"write_empty_chunks": True})
    with zarr.config.set({"array.write_empty_chunks": True}):  # pragma: no cover - zarr < 3.1.6
        return zarr.open_array(store=arr.store, path=arr.path, mode="r+")


class DemoWriter:
    """Appends episodes to a store; one writer per store (a lock file enforces it).

    Use `DemoWriter.open` as a context manager::

        with DemoWriter.open(path, attrs={"fps": 5.0, "camera": {...}}) as w:
            w.begin_episode({"subtask": "pick", "peg": 3, "peg_px": (u, v), ...})
            for ...: w.add_frame(rgb=..., encoder_xy=..., roll=..., jaw_open=..., t=...)
            w.commit_episode()      # or w.discard_episode()

    Opening trims a torn tail left by a killed writer back to the last committed episode.
    """

    def __init__(self, path: Path, root: zarr.Group, lock: WriterLock, durable: bool) -> None:
        self.path = path
        self._root = root
        self._lock = lock
        self.durable = durable
        insp = _inspect(root, path)
        if insp.errors:
            raise StoreError(f"{path}: refusing to write into a damaged store: {insp.errors[0]}")
        self.attrs: dict[str, Any] = insp.attrs
        self._ends: list[int] = insp.ends.tolist()
        n, total = insp.num_episodes, insp.num_frames
        if set(insp.meta) != set(meta_fields(insp.attrs["version"])):
            extra = sorted(set(insp.meta) - set(meta_fields(insp.attrs["version"])))
            raise StoreError(f"{path}: unknown meta arrays {extra}; written by a newer tool?")
        if insp.attrs["version"] < VERSION:
            log.warning(
                "%s is format v%d: appending v%d rows (meta rows not digested); record into a"
                " new store for v%d", path, insp.attrs["version"], insp.attrs["version"], VERSION,
            )  # fmt: skip
        if total:  # the next commit rewrites the chunk that holds the last committed frame
            for key, arr in insp.data.items():
                _check_chunk_files(path, f"data/{key}", arr, total - 1, total)
        self._meta_arrays = {k: _writing_empty_chunks(a) for k, a in insp.meta.items()}
        self._ends_array = _writing_empty_chunks(insp.ends_array)
        self._data = {k: _writing_empty_chunks(a) for k, a in insp.data.items()}
        if insp.torn:
            self._trim(n, total)
        if n == 0 and self._data:  # no committed frames: let the first episode set the schema
            for key in list(self._data):
                del self._root["data"][key]
            self._data = {}
        self._meta: dict[str, list[Any]] = {
            k: _column(path, k, a, n) for k, a in self._meta_arrays.items()
        }
        self._episode_meta: dict[str, Any] | None = None
        self._frames: list[dict[str, np.ndarray]] = []
        log.debug("opened %s for writing: %d episodes, %d frames", path, n, total)

    @classmethod
    def open(
        cls,
        path: str | os.PathLike[str],
        attrs: Mapping[str, Any] | None = None,
        *,
        create_ok: bool = True,
        durable: bool = True,
        break_lock: bool = False,
    ) -> DemoWriter:
        """Open (or create) a store for appending.

        ``attrs`` are the root attributes of a new store (``fps`` and ``camera`` required; layout,
        version, units and producer are filled in). On an existing store, ``fps``, ``units`` and
        ``camera`` in ``attrs`` must agree with the store's. ``durable`` fsyncs every commit
        (data before the commit record) so that a power cut, not only a crash, loses at most the
        episode in flight. Raises `StoreLockedError` if another writer holds the store.
        """
        path = Path(path)
        exists = (path / ".zgroup").exists() or (path / "zarr.json").exists()
        if not exists:
            if path.exists() and (not path.is_dir() or any(path.iterdir())):
                raise StoreError(
                    f"{path} exists and is not a demo store (not a zarr format 2 group)"
                )
            if not create_ok:
                raise StoreError(f"{path}: no such demo store (create_ok=False)")
            if attrs is None:
                raise StoreError(f"{path}: no such demo store; pass attrs to create one")
        lock = WriterLock(path, break_lock=break_lock)
        lock.acquire()
        try:
            if not (path / ".zgroup").exists():
                _create(path, attrs)
            _check_writable(path)
            root = _open_root(path, writable=True)
            writer = cls(path, root, lock, durable)
            if exists and attrs is not None:
                writer._check_agrees(attrs)
        except BaseException:
            lock.release()
            raise
        return writer

    def _check_agrees(self, attrs: Mapping[str, Any]) -> None:
        mine = _plain({k: attrs[k] for k in CAMERA_KEYS if k in attrs})
        for key, value in mine.items():
            if self.attrs.get(key) != value:
                raise StoreError(
                    f"{self.path}: root attr {key} is {self.attrs.get(key)!r} in the store but"
                    f" {value!r} in this session; record into a new store instead"
                )

    def _trim(self, n: int, total: int) -> None:
        """Cut every array back to the last committed episode and drop temp files."""
        torn = max([0, *(a.shape[0] - total for a in self._data.values())])
        log.warning(
            "%s: trimming the torn tail of an interrupted writer back to episode %d"
            " (%d uncommitted frames dropped)", self.path, n, torn,
        )  # fmt: skip
        for name, arr in [*self._data.items()]:
            if arr.shape[0] > total:
                log.debug("trimming data/%s from %d to %d frames", name, arr.shape[0], total)
                arr.resize((total, *arr.shape[1:]))
        for name, arr in [*self._meta_arrays.items(), ("episode_ends", self._ends_array)]:
            if arr.shape[0] > n:
                log.debug("trimming meta/%s from %d to %d rows", name, arr.shape[0], n)
                arr.resize((n, *arr.shape[1:]))
        for tmp in self.path.rglob("*.partial"):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    # -- context manager / lifetime --

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Discard an episode in flight (with a warning) and release the lock."""
        if self._episode_meta is not None:
            log.warning(
                "closing with an uncommitted episode of %d frames: discarded", len(self._frames)
            )
            self.discard_episode()
        self._lock.release()

    # -- state --

    @property
    def num_episodes(self) -> int:
        return len(self._ends)

    @property
    def num_frames(self) -> int:
        return self._ends[-1] if self._ends else 0

    @property
    def in_episode(self) -> bool:
        return self._episode_meta is not None

    @property
    def episode_frames(self) -> int:
        """Frames buffered in the episode in flight."""
        return len(self._frames)

    def counts(self, accepted_only: bool = True) -> dict[tuple[str, int], int]:
        """Committed episodes per (subtask, peg)."""
        return _counts(self._meta, accepted_only)

    def count(self, subtask: str, peg: int, accepted_only: bool = True) -> int:
        return self.counts(accepted_only).get((subtask, int(peg)), 0)

    def fingerprint(self) -> str:
        """Same as `DemoReader.fingerprint` of the committed content."""
        return _fingerprint(self.attrs, np.asarray(self._ends, np.int64), self._meta)

    # -- recording --

    def begin_episode(self, meta: Mapping[str, Any]) -> None:
        """Start buffering an episode. ``meta`` is checked now (see `schema.META_FIELDS`)."""
        if self._episode_meta is not None:
            raise RuntimeError("begin_episode while an episode is in flight; commit or discard it")
        row = coerce_meta(meta)
        row.setdefault("start_time", time.time())
        self._episode_meta, self._frames = row, []

    def add_frame(self, **fields: Any) -> int:
        """Buffer one frame (copies the arrays); returns the episode's frame count so far."""
        if self._episode_meta is None:
            raise RuntimeError("add_frame before begin_episode")
        frame = {k: self._coerce_field(k, v) for k, v in fields.items()}
        for key, arr in frame.items():
            if arr.dtype.kind in "fc" and not np.isfinite(arr).all():
                raise ValueError(
                    f"episode {self.num_episodes} frame {len(self._frames)}: {key} is"
                    f" {arr.tolist()}, not finite; frame refused (the frames before it and the"
                    " store are unchanged)"
                )
        expected = set(self._frames[0]) if self._frames else set(self._data) or None
        if expected is not None and set(frame) != expected:
            raise ValueError(
                f"frame keys {sorted(frame)} differ from the store's/episode's {sorted(expected)}"
            )
        missing = [k for k, s in DATA_FIELDS.items() if s.required and k not in frame]
        if missing:
            raise ValueError(f"frame lacks required field(s) {missing}")
        self._frames.append(frame)
        return len(self._frames)

    def _coerce_field(self, key: str, value: Any) -> np.ndarray:
        arr = np.array(value, copy=True)
        spec = DATA_FIELDS.get(key)
        if spec is not None:
            arr = _cast(key, arr, np.dtype(spec.dtype))
            if len(arr.shape) != len(spec.shape) or any(
                s is not None and s != a for s, a in zip(spec.shape, arr.shape, strict=False)
            ):
                raise ValueError(f"field {key!r}: shape {arr.shape}, expected {spec.shape}")
        elif arr.dtype.kind not in "biuf":
            raise ValueError(f"field {key!r}: only numeric extra fields can be stored")
        if key == "rgb":
            cam = self.attrs["camera"]
            if arr.shape[:2] != (cam["height"], cam["width"]):
                raise ValueError(
                    f"rgb frame is {arr.shape[1]}x{arr.shape[0]}, the store's camera is"
                    f" {cam['width']}x{cam['height']}"
                )
        known = self._data.get(key)
        if known is not None and (known.dtype != arr.dtype or known.shape[1:] != arr.shape):
            raise ValueError(
                f"field {key!r}: {arr.dtype} {arr.shape} differs from the store's"
                f" {known.dtype} {known.shape[1:]}"
            )
        return arr

    def discard_episode(self) -> None:
        """Drop the episode in flight; nothing reaches the store."""
        if self._episode_meta is not None:
            log.debug("discarded an episode of %d frames", len(self._frames))
        self._episode_meta, self._frames = None, []

    def commit_episode(self) -> int:
        """Write the episode in flight to the store; returns its index.

        A write that fails (a full disk, an I/O error) raises one `StoreError` line naming the
        store and the cause; the committed episodes are untouched and the episode stays in
        flight (commit it again once there is room, or discard it).
        """
        n = self.num_episodes
        try:
            for _ in self._commit_steps():
                pass
        except OSError as e:
            raise self._write_failed(n, e) from None
        return self.num_episodes - 1

    def _write_failed(self, n: int, e: OSError) -> StoreError:
        where = f" writing {e.filename}" if e.filename else ""
        return StoreError(
            f"{self.path}: cannot commit episode {n}{where}: {e.strerror or e}; the {n} committed"
            " episode(s) are intact, the episode in flight is not stored"
        )

    def _commit_steps(self) -> Iterator[str]:
        """The commit, one store mutation per step (tests stop it half way to fake a crash)."""
        if self._episode_meta is None:
            raise RuntimeError("commit_episode before begin_episode")
        if not self._frames:
            raise ValueError("cannot commit an episode without frames")
        if not self._lock.held:
            raise StoreError(f"{self.path}: writer is closed")
        t0 = time.perf_counter()
        stacked = {k: np.stack([f[k] for f in self._frames]) for k in self._frames[0]}
        row = {**self._episode_meta, "digest": episode_digest(stacked)}
        if "row_digest" in self._meta_arrays:
            row["row_digest"] = meta_row_digest(row)
        total, count, n = self.num_frames, len(self._frames), self.num_episodes
        touched: list[tuple[zarr.Array, int, int]] = []
        for key in sorted(stacked):
            arr = self._data[key] if key in self._data else self._new_data(key, stacked[key])
            arr.resize((total + count, *arr.shape[1:]))
            yield f"resize data/{key}"
            arr[total : total + count] = stacked[key]
            touched.append((arr, total, total + count))
            yield f"write data/{key}"
        for key in sorted(self._meta_arrays):
            arr = self._meta_arrays[key]
            arr.resize((n + 1, *arr.shape[1:]))
            yield f"resize meta/{key}"
            arr[n : n + 1] = _one_row(arr, row[key])
            touched.append((arr, n, n + 1))
            yield f"write meta/{key}"
        if self.durable:
            self._fsync(touched)
        self._ends_array.resize((n + 1,))
        yield "resize meta/episode_ends"
        self._ends_array[n] = total + count
        if self.durable:
            self._fsync([(self._ends_array, n, n + 1)])
        for key, value in row.items():
            self._meta[key].append(value)
        self._ends.append(total + count)
        dt = time.perf_counter() - t0
        log.debug(
            "committed episode %d (%s peg %s): %d frames in %.0f ms (%.1f ms/frame)",
            n, row["subtask"], row["peg"], count, dt * 1e3, dt * 1e3 / count,
        )  # fmt: skip
        self._episode_meta, self._frames = None, []
        yield "write meta/episode_ends"

    def _new_data(self, key: str, sample: np.ndarray) -> zarr.Array:
        row = sample.shape[1:]
        if key == "rgb":
            chunks, codec = (1, *row), RGB_CODEC
        else:
            chunks, codec = (DATA_CHUNK_ROWS, *row), NUMERIC_CODEC
        arr = self._root["data"].create_array(
            key, shape=(0, *row), chunks=chunks, dtype=sample.dtype, compressors=codec, fill_value=0
        )
        arr = _writing_empty_chunks(arr)
        self._data[key] = arr
        return arr

    def _fsync(self, touched: list[tuple[zarr.Array, int, int]]) -> None:
        """fsync the chunk files and metadata written for rows [start, stop) of each array."""
        dirs = set()
        for arr, start, stop in touched:
            folder = self.path / arr.path
            names = [".zarray"] + [key for _, key in _chunk_keys(arr, start, stop)]
            for name in names:
                _fsync_path(folder / name)
            dirs.add(folder)
        for folder in dirs:
            _fsync_path(folder)


def _one_row(arr: zarr.Array, value: Any) -> np.ndarray:
    """``value`` as a one-row block of ``arr``. Rows are written as slices, never as scalars: with
    numpy 1.x, zarr (3.1.5 at least) encodes a scalar string assigned to a string array as a
    nested array, which its vlen-utf8 codec then refuses."""
    if arr.dtype.kind in "OT":
        block = np.empty(1, dtype=object)
        block[0] = value
        return block
    return np.asarray(value, dtype=arr.dtype).reshape(1, *arr.shape[1:])


def _cast(key: str, arr: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``arr`` as ``dtype`` if no value changes (ints that fit, floats to a float), else raise."""
    if arr.dtype == dtype:
        return arr
    if dtype.kind == "f" and arr.dtype.kind in "biuf":
        return arr.astype(dtype)
    if dtype.kind in "iu" and arr.dtype.kind in "biu":
        out = arr.astype(dtype)
        if np.array_equal(out, arr):
            return out
        raise ValueError(f"field {key!r}: values out of range for {dtype}")
    raise ValueError(f"field {key!r}: dtype {arr.dtype} cannot be stored as {dtype}")


def _check_writable(path: Path) -> None:
    """Refuse a store with a special file anywhere (a commit would read or replace it) or a
    folder this process cannot create files in (read-only mount, permissions): both are found
    before an episode is recorded, not at its commit."""
    special = list(_special_entries(path))
    if special:
        more = f" (and {len(special) - 1} more)" if len(special) > 1 else ""
        rel, why = special[0]
        raise StoreError(f"{path}: refusing to write: {rel} {why}{more}")
    folders = [path, *(path / rel for rel in _subfolders(path))]
    for folder in folders:
        probe = folder / f".write-probe-{uuid.uuid4().hex[:8]}.partial"
        try:
            os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
            probe.unlink()
        except OSError as e:
            why = "read-only" if e.errno == errno.EROFS else "not writable"
            raise StoreError(
                f"{path}: the demo store is {why} ({folder}: {e.strerror}); nothing recorded"
            ) from None


def _subfolders(path: Path) -> list[str]:
    """Every folder under ``path``, relative to it (links not followed)."""
    out, stack = [], [path]
    while stack:
        for entry in os.scandir(stack.pop()):
            if entry.is_dir(follow_symlinks=False):
                out.append(Path(entry.path).relative_to(path).as_posix())
                stack.append(Path(entry.path))
    return out


def _fsync_path(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
