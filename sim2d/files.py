"""Reading a profile a user named: regular files only, never more than a size cap.

A FIFO named as a profile blocks a plain ``read_text()`` until a writer appears, and ``/dev/zero``
read whole exhausts memory. Every profile, camera profile and distribution file ``sim2d`` reads
goes through `read_profile_text`: opened without blocking (``O_NONBLOCK``), checked with
``fstat`` to be a regular file and read up to ``limit`` bytes, all through one descriptor.
``sim2d`` imports none of our packages, so this is its own copy of ``deploy.core.files``'s rule
(``tests/sim2d/test_profile_files.py`` checks that the two agree).
"""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path

# tomllib for the profile readers (re-exported): 3.11's, or on 3.10 (ROS 2 Humble's Python) the
# package it was taken from
if sys.version_info >= (3, 11):
    import tomllib  # noqa: F401
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # noqa: F401

#: the cap for a profile (TOML): far above any real one; the same as deploy's config cap
MAX_PROFILE_BYTES = 1 << 20

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
)


def read_profile_text(path: str | Path, limit: int = MAX_PROFILE_BYTES) -> str:
    """The UTF-8 text of ``path`` if it is a regular file of at most ``limit`` bytes, else
    ``ValueError`` (not a regular file, too large, not UTF-8) or ``OSError`` (missing,
    unreadable); every message starts with the path."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise type(e)(e.errno, f"{p}: cannot read it: {e.strerror}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        kind = next((name for test, name in _KINDS if test(st.st_mode)), "special")
        raise ValueError(f"{p}: is {kind}, not a regular file")
    with os.fdopen(fd, "rb") as f:
        if st.st_size > limit:
            raise ValueError(f"{p}: is {st.st_size} bytes, more than the {limit} allowed")
        data = f.read(limit + 1)
    if len(data) > limit:
        raise ValueError(f"{p}: is larger than the {limit} bytes allowed")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{p}: is not UTF-8 text (byte {e.start})") from None


def read_profile_text_or(path: str | Path, error: type[Exception], what: str) -> str:
    """`read_profile_text`, its refusal raised as ``error("<what> <path>: <why>")``."""
    try:
        return read_profile_text(path)
    except (OSError, ValueError) as e:
        raise error(f"{what} {e}") from None
