"""deploy.core.files: only regular files are read, with a size cap, and nothing blocks."""

from __future__ import annotations

import os
import stat
import threading
from pathlib import Path

import pytest

from deploy.core.files import FileTooLarge, NotARegularFile, read_regular, read_regular_text


def test_a_regular_file_reads(tmp_path: Path) -> None:
    p = tmp_path / "a.toml"
    p.write_text("x = 1\n")
    assert read_regular_text(p) == "x = 1\n"


def test_a_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "cfg.toml"
    os.mkfifo(fifo)
    done = threading.Event()
    err: list[BaseException] = []

    def go() -> None:
        try:
            read_regular(fifo)
        except OSError as e:
            err.append(e)
        done.set()

    threading.Thread(target=go, daemon=True).start()
    assert done.wait(5.0), "reading a FIFO blocked"
    assert isinstance(err[0], NotARegularFile) and "a FIFO" in str(err[0])
    assert str(fifo) in str(err[0])


@pytest.mark.parametrize("path", ["/dev/zero", "/dev/null"])
def test_devices_are_refused(path: str) -> None:
    with pytest.raises(NotARegularFile, match="character device"):
        read_regular(path)


def test_a_directory_is_refused(tmp_path: Path) -> None:
    with pytest.raises(NotARegularFile, match="a directory"):
        read_regular(tmp_path, what="camera config")


def test_the_size_cap(tmp_path: Path) -> None:
    p = tmp_path / "big.json"
    p.write_bytes(b" " * 101)
    assert len(read_regular(p, limit=101)) == 101
    with pytest.raises(FileTooLarge, match="101 bytes, more than the 100"):
        read_regular(p, limit=100)


def test_missing_and_undecodable_files_name_the_path(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="missing.toml"):
        read_regular(tmp_path / "missing.toml")
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe")
    with pytest.raises(ValueError, match="bin.toml: the file is not UTF-8"):
        read_regular_text(p)


@pytest.mark.parametrize("kind", ["fifo", "folder"])
def test_eval_model_that_is_not_a_file_says_what_it_is(tmp_path: Path, kind: str, capsys) -> None:
    from deploy.cli import main

    model = tmp_path / "model.onnx"
    os.mkfifo(model) if kind == "fifo" else model.mkdir()
    rc = main(["eval", "--policy", "ivs", "--model", str(model), "--trials", "1", "--no-progress"])
    err = capsys.readouterr().err
    what = "is a FIFO" if kind == "fifo" else "is a directory"
    assert rc != 0 and what in err and str(model) in err and "no such file" not in err


def test_eval_digests_only_regular_files(tmp_path: Path) -> None:
    from deploy.trials.eval import file_digest

    fifo = tmp_path / "m.onnx"
    os.mkfifo(fifo)
    with pytest.raises(NotARegularFile, match="is a FIFO"):
        file_digest(fifo)
    with pytest.raises(NotARegularFile, match="character device"):
        file_digest("/dev/zero")


def test_replace_into_writes_through_a_fifo_and_replaces_a_file(tmp_path: Path) -> None:
    import threading

    from deploy.core.files import replace_into

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()), daemon=True)
    reader.start()
    tmp = tmp_path / "a.tmp"
    tmp.write_bytes(b'{"ok": true}\n')
    replace_into(tmp, fifo)
    reader.join(5)
    assert got == [b'{"ok": true}\n'] and stat.S_ISFIFO(os.stat(fifo).st_mode) and not tmp.exists()
    plain = tmp_path / "out.json"
    plain.write_text("old")
    tmp.write_text("new")
    replace_into(tmp, plain)
    assert plain.read_text() == "new" and not tmp.exists()
    tmp.write_text("x")
    with pytest.raises(NotARegularFile, match="a directory"):
        replace_into(tmp, tmp_path)
    assert not tmp.exists()


def test_json_to_dev_null_never_replaces_it(tmp_path: Path, monkeypatch) -> None:
    """`--json /dev/null` must write through the device: a rename would put a regular file in
    its place (as root, CI's user, it would). The rename is forbidden here, so a regression fails
    this test instead of breaking the machine's /dev/null."""
    from deploy.core import conventions as cc

    real = os.replace

    def guarded(src, dst, *a, **k):
        assert str(dst) != os.devnull, "renamed a file over /dev/null"
        return real(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", guarded)
    cc.write_json({"ok": True}, os.devnull)
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)
    assert not list(Path("/dev").glob("null.tmp*"))
