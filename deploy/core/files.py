"""Reading a file a user named: regular files only, never more than a size cap.

A FIFO named as a config blocks a plain ``open()`` until a writer appears, and ``/dev/zero``
read whole exhausts memory; a directory gives a bare ``IsADirectoryError``. Every config, profile,
spec, registration and model file that ``deploy`` reads goes through ``read_regular`` /
``read_regular_text``: the file is opened without blocking (``O_NONBLOCK``), checked with
``fstat`` to be a regular file, and read up to ``limit`` bytes, all through one descriptor (no
window between the check and the read). The errors are ``OSError`` subclasses that name the
path, so callers that already report ``OSError`` report these too.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

#: the default cap for text configs (TOML / JSON): far above any real one
MAX_CONFIG_BYTES = 1 << 20
#: the cap for model files (an exported ensemble is a few MB; k = 8 at 225 px about 60 MB)
MAX_MODEL_BYTES = 1 << 30


class NotARegularFile(OSError):
    """The path is a directory, FIFO, socket or device, not a regular file."""


class FileTooLarge(OSError):
    """The file is larger than the cap for its kind."""


def file_kind(mode: int) -> str:
    """ "a FIFO", "a directory", ... for an ``st_mode`` that is not a regular file's."""
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def not_a_file(path: str | Path) -> str:
    """Why ``path`` cannot be read as a file, for a message: "no such file", "is a directory,
    not a regular file", "is a FIFO, not a regular file", "cannot be examined (...)"; or "" when
    it is a regular file. Never opens it."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return "no such file"
    except OSError as e:
        return f"cannot be examined ({e.strerror})"
    return "" if stat.S_ISREG(st.st_mode) else f"is {file_kind(st.st_mode)}, not a regular file"


def read_regular(path: str | Path, limit: int = MAX_CONFIG_BYTES, what: str = "file") -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``limit`` bytes; else
    ``NotARegularFile`` / ``FileTooLarge`` (and ``FileNotFoundError`` etc. as ``open`` raises
    them), each message starting with the path."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise type(e)(e.errno, f"{p}: cannot read the {what}: {e.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotARegularFile(
                errno.EINVAL, f"{p}: the {what} is {file_kind(st.st_mode)}, not a regular file"
            )
        if st.st_size > limit:
            raise FileTooLarge(
                errno.EFBIG, f"{p}: the {what} is {st.st_size} bytes, more than the {limit} allowed"
            )
        chunks, total = [], 0
        while True:  # a file that grows while read is still capped
            b = os.read(fd, min(1 << 20, limit + 1 - total))
            if not b:
                break
            chunks.append(b)
            total += len(b)
            if total > limit:
                raise FileTooLarge(errno.EFBIG, f"{p}: the {what} is larger than {limit} bytes")
        return b"".join(chunks)
    finally:
        os.close(fd)


def read_regular_text(path: str | Path, limit: int = MAX_CONFIG_BYTES, what: str = "file") -> str:
    """``read_regular`` decoded as UTF-8; undecodable bytes raise ``ValueError`` naming the path."""
    data = read_regular(path, limit, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: the {what} is not UTF-8 text (byte {e.start})") from None


def replace_into(tmp: str | Path, dest: str | Path) -> None:
    """Put the finished temporary file ``tmp`` at ``dest``: by an atomic rename, unless ``dest``
    is a character device or a FIFO a user named (``--json /dev/null``, ``/dev/stdout``, a pipe),
    which is written through instead, since a rename would put a regular file in its place (as
    root, even over ``/dev/null``). A block device, socket or directory at ``dest`` is refused
    (`NotARegularFile`, naming it); ``tmp`` is removed either way."""
    tmp, dest = Path(tmp), Path(dest)
    try:
        try:
            mode = os.stat(dest).st_mode
        except FileNotFoundError:
            os.replace(tmp, dest)
            return
        if stat.S_ISREG(mode):
            os.replace(tmp, dest)
        elif stat.S_ISCHR(mode) or stat.S_ISFIFO(mode):
            with open(tmp, "rb") as src, open(dest, "wb") as out:
                while chunk := src.read(1 << 20):
                    out.write(chunk)
        else:
            raise NotARegularFile(errno.EINVAL, f"{dest}: is {file_kind(mode)}; not written there")
    finally:
        tmp.unlink(missing_ok=True)
