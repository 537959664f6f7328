"""The demo store against hostile paths: one lock per store whatever the spelling, no file that is
not a regular file is ever read (a FIFO never blocks), a full disk or a read-only store is one
clear line, non-finite poses are refused. Nothing committed is lost in any of these."""

from __future__ import annotations

import errno
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from store_damage import image_chunks_hit_a_full_disk, writes_fail_under
from store_sizes import SMALL_STORE_HW
from timeboxed import within

from collect.cli import main as collect_main
from collect.cli import store_summary
from collect.lock import lock_path, read_holder
from collect.schema import LockFileError, StoreError, StoreLockedError
from collect.store import DemoReader, DemoWriter, check_store
from collect.synthetic import commit_synthetic_episode, synthetic_episode

H, W = SMALL_STORE_HW


def _add(w: DemoWriter, i: int) -> None:
    commit_synthetic_episode(w, i, H, W)


def _digests(path: Path) -> list[str]:
    return list(DemoReader(path).meta["digest"])


# ----------------------------------------------------------------------------------------------
# 9: one lock per store, whatever the path's spelling


def test_a_second_writer_through_a_symlink_is_refused(small_store: Path, tmp_path: Path) -> None:
    link = tmp_path / "link"
    link.symlink_to(small_store)
    with (
        DemoWriter.open(small_store),
        pytest.raises(StoreLockedError, match="already open for writing"),
    ):
        DemoWriter.open(link)
    with DemoWriter.open(link), pytest.raises(StoreLockedError):  # and the other way round
        DemoWriter.open(small_store)


def test_a_second_writer_through_a_path_ending_in_dotdot_is_refused(
    small_store: Path, monkeypatch
) -> None:
    # ``demos/data/..`` is the store, but its last component is "..": a lock named after the
    # spelling would be ``demos/data/...lock``, inside the store, and lock nothing.
    with DemoWriter.open(small_store / "data" / ".."):
        with pytest.raises(StoreLockedError):
            DemoWriter.open(small_store)
        monkeypatch.chdir(small_store / "meta")
        with pytest.raises(StoreLockedError):
            DemoWriter.open(Path(".."))
    assert not (small_store / "data" / "...lock").exists()


def test_readers_see_the_writer_through_any_spelling(small_store: Path, tmp_path: Path) -> None:
    link = tmp_path / "link"
    link.symlink_to(small_store)
    with DemoWriter.open(small_store):
        for spelling in (link, small_store / "data" / ".."):
            holder = read_holder(spelling)
            assert holder is not None and holder["held"], spelling
            assert any("open for writing" in w for w in check_store(spelling, deep=False).warnings)


def test_two_writer_processes_through_two_spellings_never_both_write(
    small_store: Path, tmp_path: Path
) -> None:
    link = tmp_path / "link"
    link.symlink_to(small_store)
    before = _digests(small_store)
    script = (
        "import sys\n"
        "from collect.store import DemoWriter\n"
        "from collect.synthetic import synthetic_episode\n"
        "w = DemoWriter.open(sys.argv[1], durable=False)\n"
        "print('ready', flush=True)\n"
        "sys.stdin.readline()\n"
        f"meta, frames = synthetic_episode(7, {H}, {W})\n"
        "w.begin_episode(meta)\n"
        "[w.add_frame(**f) for f in frames]\n"
        "w.commit_episode()\n"
        "w.close()\n"
    )
    first = subprocess.Popen(
        [sys.executable, "-c", script, str(small_store)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert first.stdout.readline().strip() == "ready"
        second = subprocess.run(
            [sys.executable, "-c", script, str(link)], input="\n", capture_output=True, text=True
        )
        assert second.returncode != 0 and "already open for writing" in second.stderr
        first.communicate("\n", timeout=60)
    finally:
        first.kill()
    assert first.returncode == 0
    assert _digests(small_store)[:5] == before and len(DemoReader(small_store)) == 6
    assert check_store(small_store).ok


def test_lock_file_that_is_a_symlink_is_refused_and_left_alone(
    small_store: Path, tmp_path: Path
) -> None:
    target = tmp_path / "elsewhere.txt"
    target.write_text("not yours\n")
    lock_path(small_store).symlink_to(target)
    with pytest.raises(LockFileError, match="symbolic link") as e:
        DemoWriter.open(small_store)
    assert str(lock_path(small_store)) in str(e.value)
    assert target.read_text() == "not yours\n"  # never written through the link
    assert lock_path(small_store).is_symlink()
    assert _digests(small_store) and len(DemoReader(small_store)) == 5


@pytest.mark.parametrize("kind", ["fifo", "device", "directory"])
def test_lock_file_that_is_not_a_regular_file_is_refused(small_store: Path, kind: str) -> None:
    lock = lock_path(small_store)
    if kind == "fifo":
        os.mkfifo(lock)
        what = "a FIFO"
    elif kind == "device":
        try:
            os.mknod(lock, stat.S_IFCHR | 0o600, os.makedev(1, 3))  # what /dev/null is
        except PermissionError:
            pytest.skip("creating a device node needs root")
        what = "a character device"
    else:
        lock.mkdir()
        what = "a directory"
    with pytest.raises(LockFileError, match=what):
        within(lambda: DemoWriter.open(small_store))
    report = within(lambda: check_store(small_store, deep=False))
    assert report.ok and any("lock file" in w for w in report.warnings)


# ----------------------------------------------------------------------------------------------
# 10: FIFOs inside a store are damage, never read


def test_verify_and_info_report_a_fifo_lock_file_without_blocking(small_store: Path) -> None:
    os.mkfifo(lock_path(small_store))
    report = within(lambda: check_store(small_store))
    assert report.ok
    assert any("FIFO" in w and str(lock_path(small_store)) in w for w in report.warnings)
    within(lambda: store_summary(small_store))


def _fifo_in_place_of(path: Path) -> None:
    path.unlink()
    os.mkfifo(path)


@pytest.mark.parametrize(
    "key",
    ["data/rgb/2.0.0.0", "data/encoder_xy/0.0", "meta/episode_ends/0", "meta/subtask/0"],
)
def test_a_fifo_as_a_chunk_is_reported_naming_the_key(small_store: Path, key: str) -> None:
    _fifo_in_place_of(small_store / key)
    report = within(lambda: check_store(small_store))
    assert not report.ok
    assert any(key in e and "FIFO" in e for e in report.errors), report.errors
    quick = within(lambda: check_store(small_store, deep=False))
    assert any(key in e for e in quick.errors)


@pytest.mark.parametrize(
    "key", ["data/rgb/.zarray", "meta/peg/.zarray", ".zattrs", ".zgroup", "data/roll/.zattrs"]
)
def test_a_fifo_as_zarr_metadata_is_refused_naming_the_key(small_store: Path, key: str) -> None:
    _fifo_in_place_of(small_store / key)
    report = within(lambda: check_store(small_store))
    assert not report.ok and any(key in e and "FIFO" in e for e in report.errors), report.errors
    with pytest.raises(StoreError, match="FIFO"):
        within(lambda: DemoReader(small_store))
    with pytest.raises(StoreError, match="FIFO"):
        within(lambda: DemoWriter.open(small_store))


def test_a_fifo_named_zarr_json_does_not_block(small_store: Path) -> None:
    os.mkfifo(small_store / "data" / "zarr.json")
    report = within(lambda: check_store(small_store))
    assert not report.ok and any("data/zarr.json" in e for e in report.errors), report.errors


def test_the_cli_reports_a_fifo_chunk_and_exits_1(small_store: Path, capsys) -> None:
    _fifo_in_place_of(small_store / "data/rgb/3.0.0.0")
    assert within(lambda: collect_main(["verify", str(small_store), "--no-progress"])) == 1
    assert "data/rgb/3.0.0.0" in capsys.readouterr().err


def test_a_writer_refuses_a_store_with_a_fifo_beyond_its_committed_rows(small_store: Path) -> None:
    os.mkfifo(small_store / "data" / "t" / "9")  # where a later commit would read-modify-write
    with pytest.raises(StoreError, match=r"data/t/9.*FIFO"):
        within(lambda: DemoWriter.open(small_store))
    assert len(DemoReader(small_store)) == 5


# ----------------------------------------------------------------------------------------------
# Minor: full disk, read-only store, non-finite poses


def test_a_full_disk_is_one_line_naming_the_store_and_keeps_the_committed_episodes(
    small_store: Path, monkeypatch
) -> None:
    before = _digests(small_store)
    with image_chunks_hit_a_full_disk(), DemoWriter.open(small_store, durable=True) as w:
        meta, frames = synthetic_episode(5, H, W)
        w.begin_episode(meta)
        for f in frames:
            w.add_frame(**f)
        with pytest.raises(StoreError) as e:
            w.commit_episode()
        msg = str(e.value)
        assert "\n" not in msg and str(small_store) in msg and "no space left" in msg.lower()
        assert e.value.__cause__ is None and e.value.__suppress_context__
        assert w.num_episodes == 5
    assert _digests(small_store) == before
    assert check_store(small_store).ok
    with DemoWriter.open(small_store, durable=False) as w:  # space freed: resume where it was
        _add(w, 5)
    assert len(DemoReader(small_store)) == 6 and check_store(small_store).ok


def test_a_full_disk_through_the_cli_is_one_line(tmp_path: Path, monkeypatch, capsys) -> None:
    import zarr.storage._local as local

    real_put = local._put
    calls = {"n": 0}

    def fills_up(path, value, exclusive=False):
        if "/data/rgb/" in str(path) and not str(path).endswith(".zarray"):
            calls["n"] += 1
            if calls["n"] > 20:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_put(path, value, exclusive)

    monkeypatch.setattr(local, "_put", fills_up)
    out = tmp_path / "s"
    rc = collect_main(["sim", "--out", str(out), "--reps", "1", "--pegs", "0", "--no-progress",
                       "-q"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1
    lines = [ln for ln in err.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1 and str(out) in lines[0] and "no space left" in lines[0].lower(), err
    assert "Traceback" not in err


def test_a_read_only_store_is_refused_at_open_before_recording(small_store: Path) -> None:
    before = _digests(small_store)
    with (
        writes_fail_under(small_store, errno.EROFS),
        pytest.raises(StoreError, match="read-only|not writable") as e,
    ):
        DemoWriter.open(small_store)
    assert str(small_store) in str(e.value)
    assert _digests(small_store) == before and not lock_path(small_store).exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through file modes")
def test_a_chmod_read_only_store_is_refused_at_open(small_store: Path) -> None:
    dirs = [small_store, *[p for p in small_store.rglob("*") if p.is_dir()]]
    for d in dirs:
        d.chmod(0o555)
    try:
        with pytest.raises(StoreError, match="not writable"):
            DemoWriter.open(small_store)
    finally:
        for d in dirs:
            d.chmod(0o755)


@pytest.mark.parametrize(
    "field, value",
    [("encoder_xy", [np.nan, 1.0]), ("roll", np.inf), ("t", np.nan),
     ("sim_true_tip_xy", [0.0, -np.inf])],
)  # fmt: skip
def test_non_finite_poses_are_refused_naming_episode_and_frame(
    small_store: Path, field: str, value
) -> None:
    before = _digests(small_store)
    with DemoWriter.open(small_store, durable=False) as w:
        meta, frames = synthetic_episode(5, H, W)
        w.begin_episode(meta)
        w.add_frame(**frames[0])
        with pytest.raises(ValueError, match=rf"episode 5 frame 1: {field}.*not finite"):
            w.add_frame(**{**frames[1], field: value})
        assert w.episode_frames == 1  # the bad frame was not buffered; the episode goes on
        for f in frames[1:]:
            w.add_frame(**f)
        w.commit_episode()
    assert _digests(small_store)[:5] == before and check_store(small_store).ok
