"""A single-writer lock for a demo store: a lock file with the holder's PID and hostname.

The lock file sits beside the store (``demos_A`` -> ``demos_A.lock``), not inside it, so plain
zarr readers never trip over it and copying a store never copies a lock.

Exclusion comes from ``flock`` on the lock file, which the kernel drops when the holder dies (even
by SIGKILL), so a lock left behind by a dead writer is recognised as stale and taken over. The
file's content (pid, host, process start time, command line) is for the error message, and a
second line of defence where ``flock`` is not enforced: a holder on this host whose process is
still running (same pid *and* same start time) is never taken over, and neither is one on another
host, which we cannot check (pass ``break_lock=True`` once you know it is dead).

A lock file whose content no writer of ours wrote (empty, not JSON, a pid that is not a process
id, a missing pid or host) is refused with `LockFileError` naming the file; remove it if no
recorder is running, or pass ``break_lock=True``. An empty file is first given a moment: a
writer that has just created it has not yet written its content.

One store, one lock, whatever the path's spelling: the lock file is named after the store's
resolved path (symlinks, ``..`` and relative paths resolved), and a writer also takes a
``flock`` on the store directory itself, which no spelling (a bind mount, a lock file deleted
under a running writer) escapes. The directory lock follows the lock file's rules: the kernel
drops both when the holder dies, and a directory lock still held in this process by a writer
whose lock file lock is gone (a writer abandoned without `release`, as the crash tests do) is
stale and taken over. The lock file is never opened through a symbolic link (``O_NOFOLLOW``), and
one that is a link, a FIFO, a device or a directory is refused with `LockFileError`
(``break_lock`` does not apply: remove it).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

from collect.files import IrregularFile, open_regular
from collect.schema import LockFileError, StoreError, StoreLockedError

log = logging.getLogger(__name__)

LOCK_SUFFIX = ".lock"

_DIR_HOLDERS: dict[tuple[int, int], WriterLock] = {}
"""(st_dev, st_ino) of each store directory this process holds a directory lock on -> holder."""


def lock_path(store_path: str | os.PathLike[str]) -> Path:
    """Where the writer lock of a store lives: ``<store>.lock`` next to the store's resolved
    path, so that every spelling of one store (a symlink, ``a/..``, a relative path) names one
    lock file."""
    p = Path(store_path).resolve()
    return p.with_name(p.name + LOCK_SUFFIX)


def _proc_start_time(pid: int) -> str | None:
    """The kernel's start time of ``pid`` (clock ticks since boot), or None if unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # Field 22; the command name (field 2) may contain spaces, so split after its ')'.
    fields = stat[stat.rfind(")") + 2 :].split()
    return fields[19] if len(fields) > 19 else None


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this host."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder_alive(holder: dict[str, Any]) -> bool:
    pid = int(holder["pid"])  # checked by _parse
    if not pid_alive(pid):
        return False
    started = holder.get("proc_start")
    now = _proc_start_time(pid)
    return started is None or now is None or started == now  # same start time = same process


def describe(holder: dict[str, Any]) -> str:
    """'pid 123 on host since 2024-..' for messages."""
    when = holder.get("since")
    try:
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(when)) if when else "?"
    except (TypeError, ValueError, OverflowError, OSError):
        since = "?"
    return f"pid {holder.get('pid', '?')} on {holder.get('host', '?')} since {since}"


class WriterLock:
    """Exclusive writer lock on ``<store>.lock``. Use `acquire` / `release`."""

    def __init__(self, store_path: Path, *, break_lock: bool = False) -> None:
        self.store = Path(store_path)
        self.path = lock_path(store_path)
        self.break_lock = break_lock
        self._fd: int | None = None
        self._dir_fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self, patience_s: float = 0.25) -> None:
        """Take the lock or raise `StoreLockedError` saying who holds it.

        A lock held for less than ``patience_s`` (a reader peeking with `read_holder`) is waited
        out rather than reported.
        """
        deadline = time.monotonic() + patience_s
        for _ in range(1000):
            try:
                fd, created = self._open()
            except FileNotFoundError:  # released between the two opens
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                holder, problem = _read(fd)
                holder = {} if problem else holder
                os.close(fd)
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                if time.monotonic() < deadline:
                    time.sleep(0.02)
                    continue
                raise StoreLockedError(self._locked_message(holder)) from None
            # The file may have been unlinked by a releasing holder between open and flock.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            previous, problem = _read(fd)
            if problem and not created:
                if problem == "empty" and time.monotonic() < deadline:
                    os.close(fd)  # perhaps a writer between creating and writing it: wait
                    time.sleep(0.02)
                    continue
                self._check_malformed(fd, problem)
            elif previous:
                self._check_stale(fd, previous)
            try:
                self.hold_store()
            except StoreLockedError:
                if created:
                    self.path.unlink()  # ours, empty: leave no file that reads as malformed
                os.close(fd)
                raise
            self._write(fd)
            self._fd = fd
            log.debug("acquired %s", self.path)
            return
        raise StoreLockedError(f"could not acquire {self.path}: it keeps changing under us")

    def _open(self) -> tuple[int, bool]:
        """(descriptor, created) of the lock file: created if absent, else opened, never through
        a link and never unless it is a regular file."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            flags = os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC | os.O_NOFOLLOW
            return os.open(self.path, flags, 0o644), True
        except FileExistsError:
            pass
        except OSError as e:
            raise self._cannot_create(e) from None
        try:
            return open_regular(self.path, os.O_RDWR, follow=False), False
        except IrregularFile as e:
            raise LockFileError(
                f"lock file {self.path} of demo store {self.store} is {e.kind}, not a regular"
                " file; a writer never opens a lock file through a link or reads a special file:"
                " remove it if no recorder is running"
            ) from None
        except FileNotFoundError:
            raise
        except OSError as e:
            raise self._cannot_create(e) from None

    def _cannot_create(self, e: OSError) -> StoreError:
        why = "read-only" if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM) else "unusable"
        return StoreError(
            f"demo store {self.store}: its lock file {self.path} cannot be opened for writing"
            f" ({e.strerror}): the store's folder is {why}"
        )

    def hold_store(self) -> None:
        """``flock`` the store directory itself (if it exists yet), so that a writer through a
        path this lock file's name does not see (a bind mount) is refused too. A file system
        without ``flock`` on directories is left to the lock file."""
        if self._dir_fd is not None or not self.store.is_dir():
            return
        try:
            dfd = os.open(self.store, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError:
            return
        st = os.fstat(dfd)
        key = (st.st_dev, st.st_ino)
        stale = _DIR_HOLDERS.get(key)
        if stale is not None and stale is not self and not stale.held:
            log.warning("taking over the directory lock of %s: its writer is gone", self.store)
            stale._drop_dir()
        try:
            fcntl.flock(dfd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(dfd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise StoreLockedError(
                    f"demo store {self.store} is already open for writing through another path"
                    f" (its directory is locked, though {self.path} is not); close that writer"
                    " first"
                ) from None
            log.debug("no flock on the directory %s (%s)", self.store, e.strerror)
            return
        self._dir_fd = dfd
        _DIR_HOLDERS[key] = self

    def _drop_dir(self) -> None:
        """Close the directory lock (if held) and forget it."""
        if self._dir_fd is None:
            return
        for key, holder in list(_DIR_HOLDERS.items()):
            if holder is self:
                del _DIR_HOLDERS[key]
        os.close(self._dir_fd)
        self._dir_fd = None

    def _check_malformed(self, fd: int, problem: str) -> None:
        """Called holding the flock on a lock file whose content is not a holder's record."""
        if not self.break_lock:
            os.close(fd)
            raise LockFileError(
                f"lock file {self.path} of demo store {self.store} is malformed ({problem});"
                " remove it if no recorder is running, or pass break_lock=True"
            )
        log.warning("taking over malformed lock %s (%s): break_lock=True", self.path, problem)

    def _check_stale(self, fd: int, previous: dict[str, Any]) -> None:
        """Called holding the flock on a lock file that still names a previous holder."""
        same_host = previous.get("host") == socket.gethostname()
        if previous.get("pid") == os.getpid() and same_host:
            reason = "our own process"  # an earlier writer in this process that never closed
        elif same_host and _holder_alive(previous):
            if not self.break_lock:
                os.close(fd)
                raise StoreLockedError(
                    self._locked_message(previous)
                    + " (its process is running although the file lock is free: is this a"
                    " network file system without flock?)"
                )
            reason = "break_lock=True"
        elif not same_host:
            if not self.break_lock:
                os.close(fd)
                raise StoreLockedError(
                    self._locked_message(previous)
                    + f" (another host: cannot check whether it is alive; if it is not, delete"
                    f" {self.path} or pass break_lock=True)"
                )
            reason = "break_lock=True"
        else:
            reason = f"pid {previous.get('pid')} is not running"
        log.warning("taking over stale lock %s of %s: %s", self.path, describe(previous), reason)

    def _locked_message(self, holder: dict[str, Any]) -> str:
        who = describe(holder) if holder else "another process"
        return (
            f"demo store {self.store} is already open for writing by {who}"
            f" (lock file {self.path}); close that writer first"
        )

    def _write(self, fd: int) -> None:
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "proc_start": _proc_start_time(os.getpid()),
            "since": time.time(),
            "argv": sys.argv,
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        os.fsync(fd)

    def release(self) -> None:
        """Remove the lock file and drop the lock. Safe to call twice."""
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self._fd)
        self._fd = None
        self._drop_dir()
        log.debug("released %s", self.path)


def read_holder(store_path: Path) -> dict[str, Any] | None:
    """Who holds (or last held) the store's lock, and whether they still hold it.

    Returns None when there is no lock file, else the file's content plus ``held: bool``, and
    ``problem: str`` when the content is malformed (then no other key is trusted).
    """
    path = lock_path(store_path)
    try:
        fd = open_regular(path, os.O_RDONLY, follow=False)
    except FileNotFoundError:
        return None
    except IrregularFile as e:
        return {"held": False, "problem": f"{e.kind}, not a regular file"}
    except OSError as e:
        return {"held": False, "problem": f"unreadable: {e.strerror}"}
    try:
        holder, problem = _read(fd)
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            held = False
        except OSError:
            held = True
        return {"held": held, "problem": problem} if problem else {**holder, "held": held}
    finally:
        os.close(fd)


def _read(fd: int) -> tuple[dict[str, Any], str | None]:
    """The lock file's record and None, or ({}, what is wrong with it)."""
    try:
        raw = os.pread(fd, 65536, 0)
    except OSError as e:
        return {}, f"unreadable: {e.strerror}"
    return _parse(raw)


def _parse(raw: bytes) -> tuple[dict[str, Any], str | None]:
    if not raw.strip():
        return {}, "empty"
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        return {}, "not UTF-8 text"
    except ValueError as e:
        return {}, f"not JSON: {e}"
    if not isinstance(data, dict):
        return {}, f"not a JSON object but {type(data).__name__}"
    for key in ("pid", "host"):
        if key not in data:
            return {}, f"no {key!r}"
    pid, host = data["pid"], data["host"]
    if not isinstance(pid, int) or isinstance(pid, bool) or not 0 < pid < 2**31:
        return {}, f"pid is {json.dumps(pid)}, not a process id"
    if not isinstance(host, str) or not host:
        return {}, f"host is {json.dumps(host)}, not a host name"
    return data, None
