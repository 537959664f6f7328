"""Opening the demo store's own files: regular files only, never blocking.

A FIFO in place of a chunk, a ``.zarray`` or the lock file blocks a plain ``open()`` until a
writer appears; a link to ``/dev/zero`` reads forever. The store's reader and writer open every
file they read through `open_regular`: the path is checked with ``stat`` before it is opened
(opening some devices has effects of its own), opened with ``O_NONBLOCK`` and checked again on
the descriptor, so nothing that is not a regular file is ever read. Whole small files (JSON
metadata) are read with ``deploy.core.files.read_regular``, which makes the same checks.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from deploy.core.files import NotARegularFile, file_kind

__all__ = ["IrregularFile", "NotARegularFile", "open_regular"]

LINK = "a symbolic link"


class IrregularFile(NotARegularFile):
    """``path`` is a FIFO, device, directory, socket or (where links are refused) a link;
    ``kind`` says which ("a FIFO", "a symbolic link", ...)."""

    def __init__(self, path: Path, kind: str) -> None:
        code = errno.ELOOP if kind == LINK else errno.EINVAL
        super().__init__(code, f"{path} is {kind}, not a regular file")
        self.path, self.kind = path, kind


def open_regular(path: str | Path, flags: int = os.O_RDONLY, *, follow: bool = True) -> int:
    """A descriptor of ``path`` opened with ``flags`` (plus ``O_NONBLOCK``, ``O_CLOEXEC``), or
    `IrregularFile` naming what it is instead; ``follow=False`` also refuses a symbolic link
    (``O_NOFOLLOW``). ``FileNotFoundError`` etc. pass through as ``os.open`` raises them."""
    p = Path(path)
    st = os.stat(p, follow_symlinks=follow)
    if stat.S_ISLNK(st.st_mode):
        raise IrregularFile(p, LINK)
    if not stat.S_ISREG(st.st_mode):
        raise IrregularFile(p, file_kind(st.st_mode))
    extra = os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | (0 if follow else os.O_NOFOLLOW)
    try:
        fd = os.open(p, flags | extra)
    except OSError as e:
        if e.errno == errno.ELOOP and not follow:
            raise IrregularFile(p, LINK) from None
        raise
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):  # replaced between the stat and the open
        os.close(fd)
        raise IrregularFile(p, file_kind(mode))
    return fd
