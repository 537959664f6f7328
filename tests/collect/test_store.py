"""The demo store: round trip, resume, schema checks, locking, damaged stores."""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from store_sizes import SMALL_STORE_HW

from collect.lock import lock_path
from collect.schema import StoreError, StoreLockedError
from collect.store import DemoReader, DemoWriter, check_store
from collect.synthetic import commit_synthetic_episode, store_attrs, synthetic_episode

H, W = SMALL_STORE_HW


def write_episodes(path: Path, indices: range, **open_kw) -> None:
    with DemoWriter.open(path, attrs=store_attrs(W, H), durable=False, **open_kw) as w:
        for i in indices:
            assert commit_synthetic_episode(w, i, H, W) == i


def assert_episode_is(ep, i: int) -> None:
    meta, frames = synthetic_episode(i, H, W)
    assert ep.num_frames == len(frames)
    for key in frames[0]:
        expected = np.stack([np.asarray(f[key]) for f in frames]).astype(ep.data[key].dtype)
        np.testing.assert_array_equal(ep.data[key], expected, err_msg=key)
    for key, value in meta.items():
        assert ep.meta[key] == pytest.approx(value), key


@pytest.fixture
def store(small_store: Path) -> Path:
    """A fresh copy of a five-episode store (episodes 0..4 of ``synthetic_episode``)."""
    return small_store


def test_round_trip(store: Path) -> None:
    r = DemoReader(store)
    assert len(r) == 5
    assert r.attrs["layout"] == "ivs-demo" and r.attrs["version"] == 2
    assert r.attrs["fps"] == 5.0 and r.attrs["units"]["length"] == "mm"
    assert r.attrs["producer"]["tool"] == "ivs-collect"
    assert set(r.data_keys) == {"rgb", "encoder_xy", "roll", "jaw_open", "t", "sim_true_tip_xy"}
    lengths = np.diff(np.concatenate([[0], r.episode_ends]))
    assert r.episode_ends.dtype == np.int64 and (lengths > 0).all()
    for i, ep in enumerate(r):
        assert_episode_is(ep, i)
        assert ep.meta["index"] == i and ep.meta["accepted"] is True
    only = r.episode(2, keys=["encoder_xy"])
    assert list(only.data) == ["encoder_xy"]
    assert r.counts() == {
        ("pick", 0): 1,
        ("place", 0): 1,
        ("pick", 1): 1,
        ("place", 1): 1,
        ("pick", 2): 1,
    }
    assert r.column("t").shape == (r.num_frames,)
    assert check_store(store).ok


def test_resume_appends_and_keeps_fingerprint_of_old_content(store: Path) -> None:
    before = DemoReader(store).fingerprint()
    assert DemoReader(store).fingerprint() == before  # stable across opens
    with DemoWriter.open(store, attrs=store_attrs(W, H)) as w:
        assert w.num_episodes == 5 and w.fingerprint() == before
        assert w.count("pick", 2) == 1
    write_episodes(store, range(5, 7))
    r = DemoReader(store)
    assert len(r) == 7 and r.fingerprint() != before
    assert_episode_is(r.episode(6), 6)


def test_discard_and_close_with_episode_in_flight(store: Path) -> None:
    with DemoWriter.open(store) as w:
        meta, frames = synthetic_episode(5, H, W)
        w.begin_episode(meta)
        w.add_frame(**frames[0])
        w.discard_episode()
        assert not w.in_episode and w.num_episodes == 5
        w.begin_episode(meta)
        w.add_frame(**frames[0])  # left in flight: close discards it
    assert len(DemoReader(store)) == 5
    assert not (lock_path(store)).exists()


def test_rejected_episodes_are_kept_but_not_counted(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with DemoWriter.open(path, attrs=store_attrs(W, H)) as w:
        meta, frames = synthetic_episode(0, H, W)
        w.begin_episode({**meta, "accepted": False})
        w.add_frame(**frames[0])
        w.commit_episode()
        assert w.counts() == {} and w.counts(accepted_only=False) == {("pick", 0): 1}
    assert DemoReader(path).meta["accepted"] == [False]


@pytest.mark.parametrize(
    ("meta_patch", "frame_patch", "message"),
    [
        ({"subtask": "poke"}, {}, "subtask"),
        ({"colour": "red"}, {}, "unknown episode meta"),
        ({"peg_px": (1.0,)}, {}, "peg_px"),
        ({"digest": "x"}, {}, "digest"),
        ({}, {"rgb": np.zeros((H + 1, W, 3), np.uint8)}, "camera is"),
        ({}, {"rgb": np.zeros((H, W, 3), np.float32)}, "rgb"),
        ({}, {"encoder_xy": (1.0, 2.0, 3.0)}, "encoder_xy"),
        ({}, {"jaw_open": 300}, "out of range"),
        ({}, {"note": "text"}, "numeric"),
    ],
)
def test_bad_input_is_refused(tmp_path: Path, meta_patch, frame_patch, message) -> None:
    meta, frames = synthetic_episode(0, H, W)
    with (
        DemoWriter.open(tmp_path / "s", attrs=store_attrs(W, H)) as w,
        pytest.raises(ValueError, match=message),
    ):
        w.begin_episode({**meta, **meta_patch})
        w.add_frame(**{**frames[0], **frame_patch})


def test_required_meta_and_fields(tmp_path: Path) -> None:
    meta, frames = synthetic_episode(0, H, W)
    with DemoWriter.open(tmp_path / "s", attrs=store_attrs(W, H)) as w:
        with pytest.raises(ValueError, match="'instrument' is required"):
            w.begin_episode({k: v for k, v in meta.items() if k != "instrument"})
        with pytest.raises(RuntimeError):
            w.add_frame(**frames[0])
        w.begin_episode(meta)
        with pytest.raises(ValueError, match="required"):
            w.add_frame(**{k: v for k, v in frames[0].items() if k != "t"})
        with pytest.raises(ValueError, match="without frames"):
            w.commit_episode()
        w.add_frame(**frames[0])
        with pytest.raises(ValueError, match="differ"):
            w.add_frame(**{k: v for k, v in frames[0].items() if k != "sim_true_tip_xy"})
        w.commit_episode()
        w.begin_episode(meta)  # the store's schema now includes sim_true_tip_xy
        with pytest.raises(ValueError, match="differ"):
            w.add_frame(**{k: v for k, v in frames[0].items() if k != "sim_true_tip_xy"})


def test_open_rules(tmp_path: Path, store: Path) -> None:
    with pytest.raises(StoreError, match="pass attrs"):
        DemoWriter.open(tmp_path / "new")
    with pytest.raises(StoreError, match="create_ok"):
        DemoWriter.open(tmp_path / "new", attrs=store_attrs(W, H), create_ok=False)
    with pytest.raises(StoreError, match="fps"):
        DemoWriter.open(tmp_path / "bad", attrs={**store_attrs(W, H), "fps": -1})
    with pytest.raises(StoreError, match="world_to_pixel"):
        cam = {**store_attrs(W, H)["camera"], "world_to_pixel": [[1, 0], [0, 1]]}
        DemoWriter.open(tmp_path / "bad", attrs={**store_attrs(W, H), "camera": cam})
    with pytest.raises(StoreError, match="root attr fps"):
        DemoWriter.open(store, attrs={**store_attrs(W, H), "fps": 10.0})
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "file").write_text("x")
    with pytest.raises(StoreError, match="not a demo store"):
        DemoWriter.open(tmp_path / "junk", attrs=store_attrs(W, H))
    with pytest.raises(StoreError, match="no such demo store"):
        DemoReader(tmp_path / "missing")


# ----------------------------------------------------------------------------------------------
# Locking


def test_second_writer_is_refused(store: Path) -> None:
    with DemoWriter.open(store):
        with pytest.raises(StoreLockedError) as e:
            DemoWriter.open(store)
        msg = str(e.value)
        assert f"pid {os.getpid()}" in msg and socket.gethostname() in msg
        assert "already open for writing" in msg
        assert "open for writing" in " ".join(check_store(store, deep=False).warnings)
    with DemoWriter.open(store):  # released on close
        pass


HOLDER = """
import sys, time
from collect.store import DemoWriter
w = DemoWriter.open(sys.argv[1])
print("ready", flush=True)
time.sleep(60)
"""


def test_lock_of_live_process_refused_then_taken_over_after_sigkill(store: Path, caplog) -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(store)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout.readline().strip() == "ready"
        with pytest.raises(StoreLockedError, match=f"pid {child.pid} on"):
            DemoWriter.open(store)
    finally:
        child.kill()
        child.wait()
    assert (lock_path(store)).exists()  # SIGKILL left the lock file behind
    with caplog.at_level(logging.WARNING), DemoWriter.open(store) as w:
        assert w.num_episodes == 5
    assert f"pid {child.pid} is not running" in caplog.text


def _write_lock(store: Path, **holder) -> None:
    (lock_path(store)).write_text(json.dumps({"since": time.time(), **holder}))


def test_stale_lock_from_dead_pid_is_taken_over(store: Path, caplog) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _write_lock(store, pid=dead.pid, host=socket.gethostname())
    with caplog.at_level(logging.WARNING), DemoWriter.open(store):
        pass
    assert "taking over stale lock" in caplog.text and "not running" in caplog.text


def test_lock_without_flock_but_live_holder_is_refused(store: Path) -> None:
    # What a network file system without flock would look like: the file names a live process.
    from collect.lock import _proc_start_time

    parent = os.getppid()
    _write_lock(store, pid=parent, host=socket.gethostname(), proc_start=_proc_start_time(parent))
    with pytest.raises(StoreLockedError, match="running although the file lock is free"):
        DemoWriter.open(store)
    _write_lock(store, pid=12345, host="elsewhere.example")
    with pytest.raises(StoreLockedError, match="another host"):
        DemoWriter.open(store)
    with DemoWriter.open(store, break_lock=True):
        pass


# ----------------------------------------------------------------------------------------------
# Damaged stores: reported clearly, never silently read


def _zgroup(path: Path) -> zarr.Group:
    return zarr.open_group(str(path), mode="r+", zarr_format=2)


def damage_truncate(path: Path) -> None:
    arr = _zgroup(path)["data/encoder_xy"]
    arr.resize((arr.shape[0] - 3, 2))


def damage_missing_chunk(path: Path) -> None:
    (path / "data" / "rgb" / "7.0.0.0").unlink()


def damage_missing_ends(path: Path) -> None:
    shutil.rmtree(path / "meta" / "episode_ends")


def damage_version(path: Path) -> None:
    attrs = json.loads((path / ".zattrs").read_text())
    (path / ".zattrs").write_text(json.dumps({**attrs, "version": 99}))


def damage_layout(path: Path) -> None:
    attrs = json.loads((path / ".zattrs").read_text())
    (path / ".zattrs").write_text(json.dumps({**attrs, "layout": "something"}))


def damage_non_monotonic(path: Path) -> None:
    ends = _zgroup(path)["meta/episode_ends"]
    ends[2] = ends[0]


def damage_meta_short(path: Path) -> None:
    _zgroup(path)["meta/peg"].resize((3,))


def damage_not_zarr(path: Path) -> None:
    (path / ".zgroup").unlink()


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (damage_truncate, "truncated array: data/encoder_xy has"),
        (damage_missing_chunk, "truncated array: data/rgb is missing 1 chunk"),
        (damage_missing_ends, "missing meta/episode_ends"),
        (damage_version, "unsupported ivs-demo version 99"),
        (damage_layout, "not an ivs-demo store"),
        (damage_non_monotonic, "non-monotonic meta/episode_ends at episode 2"),
        (damage_meta_short, "inconsistent lengths: meta/peg has 3 rows"),
        (damage_not_zarr, "not a zarr format 2 group"),
    ],
)
def test_damaged_store_is_reported(store: Path, damage, message) -> None:
    damage(store)
    with pytest.raises(StoreError, match=message):
        DemoReader(store)
    report = check_store(store)
    assert not report.ok and any(message in e for e in report.errors), report.errors
    with pytest.raises(StoreError, match=message):
        DemoWriter.open(store)


def test_corrupt_chunk_bytes_and_altered_data_are_caught(store: Path) -> None:
    chunk = store / "data" / "rgb" / "3.0.0.0"
    chunk.write_bytes(chunk.read_bytes()[:10])
    r = DemoReader(store)  # metadata is fine
    with pytest.raises(StoreError, match="cannot be decoded"):
        r.episode(0)
    assert any("cannot be decoded" in e for e in check_store(store).errors)
    assert "shorter than a Blosc header" in check_store(store, deep=False).errors[0]


def test_altered_data_fails_digest(store: Path) -> None:
    _zgroup(store)["data/encoder_xy"][4] = (99.0, 99.0)
    errors = check_store(store).errors
    assert errors == ["episode 0: data does not match its digest (altered or corrupt)"]
