"""The demo store's schema: layout name, version, field specs, attrs validation, digests.

Pure numpy, no zarr: `collect.store` is the only module that touches zarr; this module says what
it stores. The layout is documented in ``docs/FORMAT.md``; keep the two in step.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from deploy.core.kit import N_PEGS

LAYOUT = "ivs-demo"
"""Root attribute ``layout``: what kind of store this is."""

VERSION = 2
"""Root attribute ``version`` of the stores this code writes: bumped on any change an older
reader would misread. v2 added ``meta/row_digest`` (a digest of each episode's meta row)."""

READABLE_VERSIONS = (1, 2)
"""Versions this code reads. A v1 store has no ``meta/row_digest``: its meta rows are
range-checked but not digested."""

# Pegs on the FLS peg-transfer kit; ``meta/peg`` is an id in ``0..N_PEGS-1`` (deploy.core.kit).

SUBTASKS = ("pick", "place")
"""The two subtasks of a peg transfer, in the order the ONNX ``subtask`` input numbers them."""

ENDS_FILL = -1
"""Fill value of ``meta/episode_ends``: an entry that reads -1 was resized but never written."""

DEFAULT_UNITS = {"length": "mm", "angle": "rad", "time": "s", "pixel": "px"}


class StoreError(Exception):
    """The store is missing, damaged, of another version, or used against its rules."""


class StoreLockedError(StoreError):
    """Another writer holds the store's lock."""


class LockFileError(StoreLockedError):
    """The store's lock file has content no writer of ours wrote (empty, not JSON, bad pid)."""


class EpisodeError(StoreError):
    """One episode is unusable (meta row out of range, digest mismatch, undecodable chunk).

    The rest of the store may be fine: ``index`` says which episode, ``reason`` why.
    """

    def __init__(self, index: int, reason: str) -> None:
        super().__init__(f"episode {index}: {reason}")
        self.index = index
        self.reason = reason


@dataclass(frozen=True)
class FieldSpec:
    """One array of the store: its dtype, the shape of one row, and what it means."""

    dtype: str  # numpy dtype name; "str" for variable-length UTF-8
    shape: tuple[int | None, ...]  # shape of one frame / episode row; None = any size
    required: bool  # a commit without it is refused
    doc: str  # one line for FORMAT.md and `ivs-collect info`


DATA_FIELDS: dict[str, FieldSpec] = {
    "rgb": FieldSpec("uint8", (None, None, 3), True, "camera image, RGB, row-major (H, W, 3)"),
    "encoder_xy": FieldSpec(
        "float32", (2,), True, "tool position from the encoders, base frame, mm"
    ),
    "roll": FieldSpec("float32", (), True, "tool roll about the vertical, rad"),
    "jaw_open": FieldSpec("uint8", (), True, "1 if the jaws are open, else 0"),
    "t": FieldSpec("float64", (), True, "capture time, s, on the recorder's clock"),
    "sim_true_tip_xy": FieldSpec(
        "float32", (2,), False, "SIMULATOR ONLY: true tool tip position, base frame, mm"
    ),
}
"""Per-frame fields, stored as ``data/<key>`` with all episodes concatenated on axis 0.

Keys not listed here may be added by a producer (any numeric dtype); the first committed episode
fixes the set of keys and their row shapes for the whole store.
"""

META_FIELDS: dict[str, FieldSpec] = {
    "subtask": FieldSpec("str", (), True, "'pick' or 'place'"),
    "peg": FieldSpec("int64", (), True, f"target peg id, 0..{N_PEGS - 1}"),
    "peg_px": FieldSpec("float64", (2,), True, "target peg centre in the image, (u, v) px"),
    "instrument": FieldSpec("str", (), True, "instrument id or profile name"),
    "operator": FieldSpec("str", (), True, "who demonstrated: 'scripted', 'teleop:<user>', ..."),
    "accepted": FieldSpec("bool", (), False, "the operator accepted the demonstration"),
    "seed": FieldSpec("int64", (), False, "scene seed (-1 when not simulated)"),
    "start_time": FieldSpec("float64", (), False, "unix time the episode began, s"),
    "digest": FieldSpec("str", (), False, "blake2b-128 of the episode's data (computed on commit)"),
    "row_digest": FieldSpec(
        "str", (), False, "blake2b-128 of the episode's other meta fields (computed on commit, v2)"
    ),
}
"""Per-episode fields, stored as ``meta/<key>`` (one row per committed episode)."""

META_DEFAULTS: dict[str, Any] = {"accepted": True, "seed": -1}

COMPUTED_META = ("digest", "row_digest")
"""Meta fields the writer computes on commit; a producer never passes them."""


def meta_fields(version: int) -> tuple[str, ...]:
    """The meta arrays a store of ``version`` holds (``episode_ends`` aside)."""
    return tuple(k for k in META_FIELDS if version >= 2 or k != "row_digest")


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def validate_attrs(attrs: Mapping[str, Any]) -> list[str]:
    """Return the problems with a store's root attributes (empty when valid)."""
    problems: list[str] = []
    if attrs.get("layout") != LAYOUT:
        problems.append(f"not an {LAYOUT} store (root attr layout={attrs.get('layout')!r})")
        return problems
    version = attrs.get("version")
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        readable = " and ".join(str(v) for v in READABLE_VERSIONS)
        problems.append(f"unsupported {LAYOUT} version {version!r} (this code reads {readable})")
        return problems
    fps = attrs.get("fps")
    if not _is_number(fps) or fps <= 0:
        problems.append(f"root attr fps must be a positive number, got {fps!r}")
    if not isinstance(attrs.get("units"), Mapping):
        problems.append("root attr units missing (expected a dict such as {'length': 'mm'})")
    camera = attrs.get("camera")
    if not isinstance(camera, Mapping):
        problems.append("root attr camera missing")
    else:
        problems += _camera_problems(camera)
    if not isinstance(attrs.get("producer"), Mapping):
        problems.append("root attr producer missing")
    return problems


def _camera_problems(camera: Mapping[str, Any]) -> list[str]:
    problems = []
    for key in ("width", "height"):
        v = camera.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
            problems.append(f"camera.{key} must be a positive int, got {v!r}")
    w2p = camera.get("world_to_pixel")
    try:
        m = np.asarray(w2p, dtype=float)
        ok = m.shape == (2, 3) and bool(np.isfinite(m).all())
    except (TypeError, ValueError):
        ok = False
    if not ok:
        problems.append(f"camera.world_to_pixel must be a finite 2x3 affine, got {w2p!r}")
    k = camera.get("intrinsics")
    if k is not None:
        try:
            ok = np.asarray(k, dtype=float).shape == (3, 3)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            problems.append("camera.intrinsics must be a 3x3 matrix or null")
    return problems


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the same object always gives the same text."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def episode_digest(data: Mapping[str, np.ndarray]) -> str:
    """blake2b-128 hex digest of one episode's per-frame arrays (keys, dtypes, shapes, bytes)."""
    h = hashlib.blake2b(digest_size=16)
    for key in sorted(data):
        arr = np.ascontiguousarray(data[key])
        h.update(f"{key}|{arr.dtype.str}|{arr.shape}|".encode())
        h.update(memoryview(arr).cast("B"))
    return h.hexdigest()


def coerce_meta(meta: Mapping[str, Any]) -> dict[str, Any]:
    """Check an episode's metadata against `META_FIELDS` and return it with plain Python types.

    Raises ValueError naming the field on a missing, unknown or ill-typed entry.
    """
    unknown = set(meta) - set(META_FIELDS)
    if unknown:
        raise ValueError(
            f"unknown episode meta keys {sorted(unknown)}; allowed: {list(META_FIELDS)}"
        )
    for key in COMPUTED_META:
        if key in meta:
            raise ValueError(f"meta {key!r} is computed on commit; do not pass it")
    out: dict[str, Any] = {}
    for key, spec in META_FIELDS.items():
        if key in COMPUTED_META:
            continue
        if key in meta:
            value = meta[key]
        elif key in META_DEFAULTS:
            value = META_DEFAULTS[key]
        elif spec.required:
            raise ValueError(f"episode meta {key!r} is required ({spec.doc})")
        else:
            continue  # filled by the writer (start_time)
        out[key] = _coerce_value(key, spec, value)
    problems = meta_row_problems(out)
    if problems:
        raise ValueError(f"episode meta {problems[0]}")
    return out


def meta_row_problems(row: Mapping[str, Any]) -> list[str]:
    """What is out of range in one episode's meta row: peg id, subtask name, peg pixel.

    Each problem starts with the field's name; empty when the row is usable.
    """
    problems = []
    subtask = row.get("subtask")
    if subtask not in SUBTASKS:
        problems.append(f"'subtask' must be one of {SUBTASKS}, got {subtask!r}")
    peg = row.get("peg")
    if not isinstance(peg, int) or isinstance(peg, bool) or not 0 <= peg < N_PEGS:
        problems.append(f"'peg' must be a peg id 0..{N_PEGS - 1} of the kit, got {peg!r}")
    px = row.get("peg_px")
    try:
        finite = np.shape(px) == (2,) and bool(np.isfinite(np.asarray(px, dtype=float)).all())
    except (TypeError, ValueError):
        finite = False
    if not finite:
        problems.append(f"'peg_px' must be two finite pixel coordinates, got {px!r}")
    return problems


def meta_row_digest(row: Mapping[str, Any]) -> str:
    """blake2b-128 hex digest of one episode's meta row, ``row_digest`` itself left out.

    Values are normalised through their `FieldSpec` first, so a row digests the same whether it
    comes from the writer's buffer or back from the store.
    """
    plain = {}
    for key, spec in META_FIELDS.items():
        if key == "row_digest" or key not in row:
            continue
        value = row[key]
        if spec.dtype == "str":
            plain[key] = str(value)
        elif spec.dtype == "bool":
            plain[key] = bool(value)
        else:
            plain[key] = np.asarray(value, dtype=spec.dtype).tolist()
    return hashlib.blake2b(canonical_json(plain).encode(), digest_size=16).hexdigest()


def _coerce_value(key: str, spec: FieldSpec, value: Any) -> Any:
    if spec.dtype == "str":
        if not isinstance(value, str):
            raise ValueError(f"episode meta {key!r} must be a str, got {type(value).__name__}")
        return value
    if spec.dtype == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"episode meta {key!r} must be a bool, got {value!r}")
        return bool(value)
    arr = np.asarray(value)
    if arr.shape != spec.shape:
        raise ValueError(f"episode meta {key!r} must have shape {spec.shape}, got {arr.shape}")
    if spec.dtype.startswith("int"):
        if arr.dtype.kind not in "iu":
            raise ValueError(f"episode meta {key!r} must be an integer, got {value!r}")
        return int(arr)
    out = arr.astype(spec.dtype)
    if not np.isfinite(out).all():
        raise ValueError(f"episode meta {key!r} must be finite, got {value!r}")
    return out.tolist() if out.shape else float(out)
