"""The job journal: one JSON line per job start and end, fsync'd, in the daemon's state folder.

A daemon that was killed mid-job (SIGKILL, a crash, power loss) leaves a ``start`` line without
its ``end``. The next daemon on that folder reads the journal, reports that job in /jobs as
``interrupted``, and continues the job ids after the highest one it finds, so the ids in the
log never repeat. The last ``keep`` jobs are kept: the file is rewritten (a temporary file,
fsync'd, renamed over it) when the daemon starts and whenever it has grown by ``10 * keep``
lines. ``ivs-deploy-jobs.lock`` beside it holds an exclusive ``flock``: a second daemon on the
same folder refuses to start.

Lines (``v`` is the format version)::

    {"v": 1, "event": "start", "job": 3, "kind": "subtask", "params": {...}, "t": 1765..., "pid": 812}
    {"v": 1, "event": "end", "job": 3, "state": "done", "aborted": false, "error": null, "t": ...}

A torn last line (the power went during the write) is skipped.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

from deploy.core.files import read_regular
from deploy.daemon.config import DaemonConfigError

log = logging.getLogger(__name__)

JOURNAL_NAME = "ivs-deploy-jobs.jsonl"
LOCK_NAME = "ivs-deploy-jobs.lock"
VERSION = 1
MAX_BYTES = 16 << 20  # far above what ``keep`` jobs and the lines between rewrites take


class Journal:
    """The journal of one daemon: ``restored`` holds the jobs it found (oldest first, as
    dicts), ``interrupted`` the ids of those that were running when the last daemon stopped,
    ``next_id`` the first id this daemon gives."""

    def __init__(self, folder: str | Path, keep: int = 50) -> None:
        self.folder = Path(folder)
        self.path = self.folder / JOURNAL_NAME
        self.keep = keep
        self._lock = threading.Lock()
        self._recent: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self._lines = 0
        self._failed = False
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            self._lock_fd = os.open(self.folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o600)
        except OSError as e:
            raise DaemonConfigError(f"job journal folder {self.folder}: {e.strerror}") from e
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            self._unlock()
            raise DaemonConfigError(
                f"another daemon uses the job journal in {self.folder} (its lock is held)"
            ) from e
        try:
            self.restored, self.interrupted, self.next_id = self._read()
            self._rewrite()
            self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - kept open
        except OSError as e:
            self._unlock()
            raise DaemonConfigError(f"job journal {self.path}: {e.strerror or e}") from e
        except BaseException:
            self._unlock()
            raise

    # --- reading ---------------------------------------------------------------------------
    def _read(self) -> tuple[list[dict[str, Any]], list[int], int]:
        try:
            raw = read_regular(self.path, MAX_BYTES, "job journal")
        except FileNotFoundError:
            return [], [], 1
        except OSError as e:
            raise DaemonConfigError(f"{e} (move it aside to start afresh)") from e
        jobs: OrderedDict[int, dict[str, Any]] = OrderedDict()
        top = 0
        for n, line in enumerate(raw.decode("utf-8", "replace").splitlines(), 1):
            try:
                rec = json.loads(line)
                job = rec["job"]
                if not isinstance(job, int) or isinstance(job, bool) or job < 1:
                    raise ValueError(f"job id {job!r}")
            except (ValueError, KeyError, TypeError) as e:
                log.warning(
                    "job journal: line skipped",
                    extra={"fields": {"path": str(self.path), "line": n, "why": str(e)[:80]}},
                )
                continue
            top = max(top, job)
            if rec.get("event") == "start":
                jobs[job] = {
                    "id": job,
                    "kind": rec.get("kind"),
                    "params": rec.get("params") or {},
                    "started": rec.get("t"),
                    "state": None,
                }
            elif rec.get("event") == "end" and job in jobs:
                jobs[job].update(
                    state=rec.get("state"),
                    aborted=bool(rec.get("aborted")),
                    error=rec.get("error"),
                    ended=rec.get("t"),
                )
        interrupted: list[int] = []
        now = time.time()
        for job in jobs.values():
            if job["state"] is None:  # started, never ended: the daemon died under it
                interrupted.append(job["id"])
                job.update(
                    state="interrupted",
                    aborted=False,
                    ended=now,
                    error="the daemon stopped while this job ran (killed, crashed or lost "
                    f"power); restarted at {time.strftime('%Y-%m-%dT%H:%M:%S%z')}",
                )
        kept = list(jobs.values())[-self.keep :]
        for job in kept:
            self._recent[job["id"]] = job
        if interrupted:
            log.warning(
                "job journal: jobs interrupted by the last stop",
                extra={"fields": {"jobs": interrupted, "path": str(self.path)}},
            )
        return kept, interrupted, top + 1

    # --- writing ---------------------------------------------------------------------------
    @staticmethod
    def _lines_of(job: dict[str, Any]) -> list[dict[str, Any]]:
        start = {"v": VERSION, "event": "start", "job": job["id"], "kind": job["kind"]}
        start.update(params=job["params"], t=job["started"])
        if job.get("state") in (None, "running"):
            return [start]
        end = {"v": VERSION, "event": "end", "job": job["id"], "state": job["state"]}
        end.update(aborted=bool(job.get("aborted")), error=job.get("error"), t=job.get("ended"))
        return [start, end]

    def _rewrite(self) -> None:
        """The last ``keep`` jobs, written to a temporary file that replaces the journal."""
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            for job in self._recent.values():
                for rec in self._lines_of(job):
                    f.write(json.dumps(rec, default=str) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        dir_fd = os.open(self.folder, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        self._lines = 0

    def _append(self, rec: dict[str, Any]) -> None:
        try:
            self._file.write(json.dumps(rec, default=str) + "\n")
            self._file.flush()
            os.fsync(self._file.fileno())
            self._lines += 1
            if self._lines > 10 * self.keep:
                self._file.close()
                self._rewrite()
                self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115
        except (OSError, ValueError) as e:  # a full disk must not stop an abort or a job
            if not self._failed:
                log.error("job journal write failed", extra={"fields": {"error": str(e)}})
            self._failed = True

    def start(self, job: Any) -> None:
        rec = {"id": job.id, "kind": job.kind, "params": job.params, "started": job.started}
        with self._lock:
            self._recent[job.id] = {**rec, "state": None}
            while len(self._recent) > self.keep:
                self._recent.popitem(last=False)
            self._append(self._lines_of(self._recent[job.id])[0])

    def end(self, job: Any) -> None:
        with self._lock:
            entry = self._recent.get(job.id)
            if entry is not None:
                entry.update(
                    state=job.state, aborted=job.abort.is_set(), error=job.error, ended=job.ended
                )
            end = {"v": VERSION, "event": "end", "job": job.id, "state": job.state}
            end.update(aborted=job.abort.is_set(), error=job.error, t=job.ended)
            self._append(end)

    def close(self) -> None:
        with self._lock:
            with contextlib.suppress(OSError, ValueError):
                self._file.close()
            self._unlock()

    def _unlock(self) -> None:
        fd, self._lock_fd = self._lock_fd, -1
        if fd >= 0:
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
