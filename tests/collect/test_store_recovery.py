"""Crash recovery, as a property: whatever a killed writer left, readers see exactly the
committed episodes, and the next writer trims the torn tail and carries on."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st

from collect.store import DemoReader, DemoWriter, check_store
from collect.synthetic import store_attrs, synthetic_episode

H, W = 4, 6


def begin(w: DemoWriter, i: int) -> None:
    meta, frames = synthetic_episode(i, H, W)
    w.begin_episode(meta)
    for f in frames:
        w.add_frame(**f)


def die(w: DemoWriter) -> None:
    """What SIGKILL does to a writer: the flock goes, the lock file and the files stay."""
    os.close(w._lock._fd)
    w._lock._fd = None


def assert_exactly(path: Path, n: int) -> None:
    r = DemoReader(path)
    assert len(r) == n
    for i in range(n):
        meta, frames = synthetic_episode(i, H, W)
        ep = r.episode(i)
        assert ep.meta["digest"] is not None and ep.meta["seed"] == meta["seed"]
        np.testing.assert_array_equal(ep.data["rgb"], np.stack([f["rgb"] for f in frames]))
        np.testing.assert_array_equal(ep.data["t"], [f["t"] for f in frames])


_TEMPLATES: dict[int, Path] = {}


def _template(committed: int) -> Path:
    """A clean store with ``committed`` episodes, built once per test session and copied."""
    if committed not in _TEMPLATES:
        root = Path(tempfile.mkdtemp(prefix="ivs-template-"))
        atexit.register(shutil.rmtree, root, True)
        path = root / "s"
        with DemoWriter.open(path, attrs=store_attrs(W, H), durable=False) as w:
            for i in range(committed):
                begin(w, i)
                w.commit_episode()
        _TEMPLATES[committed] = path
    return _TEMPLATES[committed]


# A torn tail can also be torn further: a trim killed half way, stray chunk files, temp files.
damage = st.lists(
    st.tuples(st.sampled_from(["shrink", "grow", "partial", "drop_chunk"]), st.integers(0, 99)),
    max_size=3,
)


@settings(
    max_examples=int(os.environ.get("IVS_STORE_EXAMPLES", "15")),
    deadline=None,
)
@given(
    committed=st.integers(0, 2),
    steps=st.integers(0, 40),
    extra=damage,
    trim_first=st.booleans(),
)
def test_reader_sees_exactly_the_committed_episodes(committed, steps, extra, trim_first) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="ivs-recovery-"))
    try:
        path = tmp / "s"
        shutil.copytree(_template(committed), path)
        w = DemoWriter.open(path, durable=False)
        fp = DemoReader(path).fingerprint()
        begin(w, committed)
        for _ in zip(range(steps), w._commit_steps(), strict=False):
            pass
        n = w.num_episodes  # the last step is the commit itself
        die(w)
        if n == committed:
            _tear_further(path, committed, extra)
        assert_exactly(path, n)
        if n == committed:
            assert DemoReader(path).fingerprint() == fp
        if trim_first:  # a writer that opens, trims and closes without recording
            DemoWriter.open(path, durable=False).close()
            assert_exactly(path, n)
        with DemoWriter.open(path, durable=False) as w2:
            assert w2.num_episodes == n
            begin(w2, n)
            w2.commit_episode()
        assert_exactly(path, n + 1)
        report = check_store(path)
        assert report.ok and not report.warnings, (report.errors, report.warnings)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _tear_further(path: Path, committed: int, ops: list[tuple[str, int]]) -> None:
    """Damage only what lies beyond the committed region."""
    g = zarr.open_group(str(path), mode="r+", zarr_format=2)
    total = int(g["meta/episode_ends"][committed - 1]) if committed else 0
    data = sorted(g["data"].array_keys()) if "data" in g else []
    for op, k in ops:
        if op == "partial":
            (path / "meta" / "peg" / f"0.{k:032x}.partial").write_bytes(b"half a chunk")
            continue
        if not data:
            continue
        arr = g["data"][data[k % len(data)]]
        if op == "shrink" and arr.shape[0] > total:
            arr.resize((total + k % (arr.shape[0] - total + 1), *arr.shape[1:]))
        elif op == "grow":
            arr.resize((arr.shape[0] + 1 + k % 5, *arr.shape[1:]))
        elif op == "drop_chunk" and arr.shape[0] > total and arr.ndim == 4:
            chunk = path / "data" / data[k % len(data)] / f"{arr.shape[0] - 1}.0.0.0"
            chunk.unlink(missing_ok=True)
