"""Hostile and damaged stores: refused by name, never a crash, never read as if sound.

The chunk-level damages run the reader in a subprocess (``ivs-collect verify`` and a
`DemoReader` read of every episode), so that a decompressor reading past a buffer shows up as a
signal exit instead of taking the test run down with it.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from store_damage import DAMAGES, LOCK_CONTENTS, set_meta, write_lock
from store_sizes import SMALL_STORE_HW

from collect.cli import main as collect_main
from collect.cli import store_summary
from collect.lock import lock_path
from collect.schema import VERSION, EpisodeError, LockFileError, StoreError
from collect.store import DemoReader, DemoWriter, check_store
from collect.synthetic import store_attrs, synthetic_episode

H, W = SMALL_STORE_HW
EPISODES = 5
REPO = Path(__file__).resolve().parents[2]
V1_ASSET = REPO / "tests" / "assets" / "store_v1"

# Runs verify as the CLI does, then reads every episode; exit 1 only if both refuse the store.
DRIVER = """
import sys
from collect.cli import main
from collect.store import DemoReader, StoreError
verify_rc = main(["verify", sys.argv[1]])
try:
    r = DemoReader(sys.argv[1])
    for i in range(len(r)):
        r.episode(i)
    reader_rc = 0
except StoreError as e:
    print(f"reader: error: {e}", file=sys.stderr)
    reader_rc = 1
sys.exit(1 if verify_rc == reader_rc == 1 else 10 * verify_rc + reader_rc + 2)
"""


@pytest.fixture
def store(small_store: Path) -> Path:
    return small_store


def run_driver(store: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", DRIVER, str(store)],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Every kind of damage, through the reader in a subprocess


RANDOMISED = ("truncate-header", "truncate-mid", "random-chunk", "larger-header", "flipped-body")


@pytest.mark.parametrize(
    ("kind", "seed"),
    [(k, 0) for k in sorted(DAMAGES)] + [(k, s) for k in RANDOMISED for s in (1, 2)],
)
def test_damage_is_refused_without_a_crash(store: Path, kind: str, seed: int) -> None:
    done = DAMAGES[kind](store, np.random.default_rng([seed, 17]))
    res = run_driver(store)
    assert res.returncode >= 0, f"{kind} ({done.detail}): killed by signal {-res.returncode}"
    assert res.returncode == 1, f"{kind} ({done.detail}) accepted:\n{res.stdout}\n{res.stderr}"
    assert "Traceback" not in res.stderr, res.stderr
    verify_err = [ln for ln in res.stderr.splitlines() if ln.startswith("error: ")]
    reader_err = [ln for ln in res.stderr.splitlines() if ln.startswith("reader: error: ")]
    assert verify_err and reader_err, res.stderr
    expect = done.expect or "chunk file "
    assert any(expect in ln for ln in verify_err), (expect, res.stderr)
    assert any(expect in ln for ln in reader_err), (expect, res.stderr)


NEEDS_DECODING = {"altered-data", "flipped-body"}  # sound headers: only the digest tells


@pytest.mark.parametrize("kind", sorted(set(DAMAGES) - NEEDS_DECODING))
def test_quick_verify_and_info_see_every_damage_that_needs_no_decoding(
    store: Path, kind: str
) -> None:
    DAMAGES[kind](store, np.random.default_rng([0, 17]))
    assert not check_store(store, deep=False).ok
    with contextlib.suppress(StoreError):  # info may refuse the store outright: as good
        assert store_summary(store)["problems"]


def test_an_undamaged_copy_passes_the_same_driver(store: Path) -> None:
    res = run_driver(store)
    assert res.returncode == 2, res.stderr  # both accepted it (0, 0)
    assert "ok:" in res.stdout


# ----------------------------------------------------------------------------------------------
# The chunk check itself: what it says


def _rgb_chunk(store: Path, i: int = 2) -> Path:
    return store / "data" / "rgb" / f"{i}.0.0.0"


@pytest.mark.parametrize("cut", [0, 5, 15])
def test_chunk_shorter_than_a_header(store: Path, cut: int) -> None:
    chunk = _rgb_chunk(store)
    chunk.write_bytes(chunk.read_bytes()[:cut])
    with pytest.raises(EpisodeError, match="shorter than a Blosc header") as e:
        DemoReader(store).episode(0)
    assert e.value.index == 0 and "data/rgb/2.0.0.0" in e.value.reason
    quick = check_store(store, deep=False)  # reads the headers, not the data
    assert quick.errors == [
        f"chunk file data/rgb/2.0.0.0 is {cut} bytes, shorter than a Blosc header (16 bytes)"
    ]
    assert quick.errors[0] in store_summary(store)["problems"]


def test_truncated_chunk_names_both_sizes(store: Path) -> None:
    chunk = _rgb_chunk(store)
    raw = chunk.read_bytes()
    chunk.write_bytes(raw[:100])
    with pytest.raises(EpisodeError, match=rf"is 100 bytes but its Blosc header says {len(raw)}"):
        DemoReader(store).episode(0)


def test_header_stating_another_decoded_size(store: Path) -> None:
    chunk = _rgb_chunk(store)
    raw = bytearray(chunk.read_bytes())
    struct.pack_into("<I", raw, 4, H * W * 3 * 4)
    chunk.write_bytes(bytes(raw))
    with pytest.raises(EpisodeError, match="but a chunk of this array holds"):
        DemoReader(store).episode(0)


def test_other_episodes_stay_readable(store: Path) -> None:
    chunk = _rgb_chunk(store)
    chunk.write_bytes(chunk.read_bytes()[:40])
    r = DemoReader(store)
    bad = r.episode_slice(0)
    assert bad.start <= 2 < bad.stop
    for i in range(1, len(r)):
        assert r.episode(i).num_frames > 0
    assert r.episode(0, keys=["encoder_xy"]).num_frames == bad.stop - bad.start


def test_writer_refuses_a_store_whose_last_chunk_is_unsound(store: Path) -> None:
    chunk = store / "data" / "encoder_xy" / "0.0"
    chunk.write_bytes(chunk.read_bytes()[:20])
    with pytest.raises(StoreError, match="chunk file data/encoder_xy/0.0"):
        DemoWriter.open(store)


# ----------------------------------------------------------------------------------------------
# Codecs: checked in .zarray before zarr builds one


def test_pickle_filter_is_refused_before_any_codec_exists(store: Path, monkeypatch) -> None:
    spec_file = store / "data" / "roll" / ".zarray"
    spec = json.loads(spec_file.read_text())
    spec_file.write_text(json.dumps({**spec, "filters": [{"id": "pickle"}]}))
    import numcodecs

    def no_codec(config):  # zarr must not get as far as building a codec from the metadata
        raise AssertionError(f"codec built from {config}")

    monkeypatch.setattr(numcodecs, "get_codec", no_codec)
    for call in (DemoReader, DemoWriter.open):
        with pytest.raises(
            StoreError, match=r"data/roll: codec 'pickle' \(filter\) is not allowed"
        ):
            call(store)
    assert "data/roll: codec 'pickle'" in check_store(store).errors[0]


@pytest.mark.parametrize(
    ("array", "compressor", "message"),
    [
        ("data/t", {"id": "zlib", "level": 1}, "data/t: codec 'zlib' (level=1)"),
        ("meta/peg", None, "meta/peg: compressor None"),
        ("data/rgb", {"id": "blosc", "cname": "zstd", "clevel": 9, "shuffle": 2, "blocksize": 0},
         "data/rgb: codec 'blosc' (cname='zstd', clevel=9"),
    ],
)  # fmt: skip
def test_compressor_outside_the_allow_list(store: Path, array, compressor, message) -> None:
    spec_file = store / array / ".zarray"
    spec_file.write_text(
        json.dumps({**json.loads(spec_file.read_text()), "compressor": compressor})
    )
    with pytest.raises(StoreError, match="is not allowed") as e:
        DemoReader(store)
    assert message in str(e.value)


def test_string_array_without_vlen_utf8_is_refused(store: Path) -> None:
    spec_file = store / "meta" / "subtask" / ".zarray"
    spec_file.write_text(json.dumps({**json.loads(spec_file.read_text()), "filters": None}))
    with pytest.raises(
        StoreError, match="meta/subtask: a string array without vlen-utf8 is not allowed"
    ):
        DemoReader(store)


# ----------------------------------------------------------------------------------------------
# Meta rows: range-checked always, digested in v2


@pytest.mark.parametrize(
    ("key", "value", "reason"),
    [
        ("peg", 99, "'peg' must be a peg id 0..11 of the kit, got 99"),
        ("peg", -5, "'peg' must be a peg id 0..11 of the kit, got -5"),
        ("peg_px", [float("nan"), 3.0], "'peg_px' must be two finite pixel coordinates"),
        ("subtask", "grasp", "'subtask' must be one of ('pick', 'place'), got 'grasp'"),
    ],
)
def test_meta_row_out_of_range(store: Path, key, value, reason) -> None:
    set_meta(store, key, 1, value)
    quick = check_store(store, deep=False)
    assert any(e.startswith("episode 1: bad meta row: ") and reason in e for e in quick.errors)
    assert any(reason in p for p in store_summary(store)["problems"])  # info shows it too
    r = DemoReader(store, verify_digests=False)  # range checks do not depend on digests
    with pytest.raises(EpisodeError, match="bad meta row") as e:
        r.episode(1)
    assert e.value.index == 1 and reason in e.value.reason
    r.episode(0)


def test_swapped_subtask_fails_the_row_digest(store: Path) -> None:
    set_meta(
        store, "subtask", 2, "place" if synthetic_episode(2)[0]["subtask"] == "pick" else "pick"
    )
    expected = "episode 2: meta row does not match its row_digest (altered or corrupt)"
    assert check_store(store, deep=False).errors == [expected]
    with pytest.raises(EpisodeError, match="row_digest"):
        DemoReader(store).episode(2)
    DemoReader(store, verify_digests=False).episode(2)  # the caller opted out


def test_reader_checks_the_data_digest_when_it_reads(store: Path) -> None:
    arr = zarr.open_array(str(store / "data" / "encoder_xy"), mode="r+", zarr_format=2)
    arr[1] = np.asarray(arr[1]) + 1.0
    with pytest.raises(EpisodeError, match="episode 0: data does not match its digest"):
        DemoReader(store).episode(0)
    assert DemoReader(store, verify_digests=False).episode(0).num_frames > 0
    assert DemoReader(store).episode(0, keys=["rgb"]).num_frames > 0  # a part has no digest


def test_writer_refuses_meta_it_would_refuse_to_read(tmp_path: Path) -> None:
    meta, frames = synthetic_episode(0, H, W)
    with DemoWriter.open(tmp_path / "s", attrs=store_attrs(W, H)) as w:
        with pytest.raises(ValueError, match="'peg' must be a peg id 0..11"):
            w.begin_episode({**meta, "peg": 12})
        w.begin_episode(meta)
        for f in frames:
            w.add_frame(**f)
        w.commit_episode()
    assert check_store(tmp_path / "s").ok


# ----------------------------------------------------------------------------------------------
# Format v1 (no meta digests): still readable, and appended to as v1


def test_v1_store_stays_readable(tmp_path: Path, capsys) -> None:
    r = DemoReader(V1_ASSET)
    assert r.version == 1 and VERSION == 2 and len(r) == 3
    for i in range(len(r)):
        r.episode(i)
    report = check_store(V1_ASSET)
    assert report.ok and "meta rows not digested (format v1)" in report.warnings
    assert collect_main(["verify", str(V1_ASSET)]) == 0
    assert "warning: meta rows not digested (format v1)" in capsys.readouterr().out


def test_v1_store_is_appended_to_as_v1_and_still_range_checked(tmp_path: Path) -> None:
    path = tmp_path / "v1"
    shutil.copytree(V1_ASSET, path)
    before = DemoReader(path).fingerprint()
    meta, frames = synthetic_episode(3, 6, 8)
    with DemoWriter.open(path) as w:
        w.begin_episode(meta)
        for f in frames:
            w.add_frame(**f)
        w.commit_episode()
    r = DemoReader(path)
    assert r.version == 1 and len(r) == 4 and "row_digest" not in r.meta
    assert check_store(path).ok
    set_meta(path, "peg", 0, 99)
    assert check_store(path, deep=False).errors[0].startswith("episode 0: bad meta row")
    assert DemoReader(path).fingerprint() != before


# ----------------------------------------------------------------------------------------------
# Lock files no writer of ours wrote


@pytest.mark.parametrize("kind", sorted(LOCK_CONTENTS))
def test_malformed_lock_file_is_a_clear_error(store: Path, kind: str, capsys) -> None:
    content = LOCK_CONTENTS[kind]
    lock = write_lock(store, content)
    with pytest.raises(LockFileError) as e:
        DemoWriter.open(store)
    message = str(e.value)
    assert str(lock) in message and "malformed" in message
    assert "remove it if no recorder is running" in message
    assert lock.read_bytes() == content  # nothing is overwritten behind the user's back
    report = check_store(store)
    assert report.ok and any(str(lock_path(store)) in w for w in report.warnings)
    assert collect_main(["info", str(store)]) == 0
    assert collect_main(["verify", str(store)]) == 0
    assert "Traceback" not in capsys.readouterr().err
    with DemoWriter.open(store, break_lock=True) as w:  # the documented way out
        assert w.num_episodes == EPISODES
