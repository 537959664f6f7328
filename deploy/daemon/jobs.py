"""Motion jobs: one at a time, each in a worker thread, each with its own abort event.

``JobRunner.submit`` refuses a second job while one runs (409), and asks the session to vet
the request against its state first (``check_subtask`` / ``check_trial``, optional), so a pick
while holding is refused before anything moves. ``abort`` sets the running job's event and
calls ``session.abort()`` from the caller's thread (the request thread of ``/abort``, or the
shutdown), so the robot is told to hold at once even when the job's own thread is blocked; the
session's loops check the event every tick.

A worker that has not returned ``abort_grace_s`` after its abort (blocked in a camera read, a
policy query, a driver call) is *given up*: its job ends as ``error`` ("did not return"), the
slot is free, and motion requests get 503 naming the stuck job until the worker comes back
(the daemon never runs a second worker beside a stuck one). ``/status`` shows it as
``daemon.stuck``. A worker that comes back late changes nothing in its job's record.

With a ``Journal`` every start and end is written (fsync'd) before it is acted on or reported,
and the jobs it restores (``interrupted`` ones included) are the first of /jobs.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import threading
import time
from collections import Counter, deque
from typing import Any

from deploy.daemon.validate import RequestError

log = logging.getLogger(__name__)

#: A job's states: running, done, error (raised, or given up after an abort), interrupted
#: (restored from the journal: the daemon stopped while it ran).
STATES = ("running", "done", "error", "interrupted")


class Job:
    """One motion request run in a worker thread."""

    def __init__(self, job_id: int, kind: str, params: dict[str, Any]) -> None:
        self.id = job_id
        self.kind = kind
        self.params = params
        self.abort = threading.Event()
        self.done = threading.Event()
        self.state = "running"  # STATES
        self.started = time.time()
        self.ended: float | None = None
        self.result: Any = None
        self.error: str | None = None
        self.aborted_at: float | None = None  # monotonic time of the first abort
        self.given_up = False  # the worker did not return in time after the abort
        self.restored = False  # read back from the journal

    @classmethod
    def from_journal(cls, rec: dict[str, Any]) -> Job:
        job = cls(int(rec["id"]), str(rec.get("kind")), dict(rec.get("params") or {}))
        job.state = str(rec.get("state"))
        job.started = float(rec.get("started") or 0.0)
        job.ended = float(rec["ended"]) if rec.get("ended") is not None else None
        job.error = rec.get("error")
        job.restored = True
        if rec.get("aborted"):
            job.abort.set()
        job.done.set()
        return job

    def to_dict(self) -> dict[str, Any]:
        d = {
            "id": self.id,
            "kind": self.kind,
            "params": self.params,
            "state": self.state,
            "aborted": self.abort.is_set(),
            "started": self.started,
            "ended": self.ended,
            "seconds": (self.ended or time.time()) - self.started,
            "result": self.result,
            "error": self.error,
        }
        if self.restored:
            d["restored"] = True
        return d


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def jsonable(value: Any) -> Any:
    """``value`` made strict-JSON-serialisable: unknown objects become strings, NaN/Inf null."""
    return _finite(json.loads(json.dumps(value, default=str)))


class JobRunner:
    """The job slot, the recent history and the counters of job outcomes."""

    def __init__(self, history: int, abort_grace_s: float = 1.0, journal: Any = None) -> None:
        self.session: Any = None  # set once the session is built (None while loading)
        self.abort_grace_s = abort_grace_s
        self.journal = journal
        self._lock = threading.Lock()
        self._current: Job | None = None
        self._stuck: Job | None = None
        self._history: deque[Job] = deque(maxlen=history)
        self.states: Counter[str] = Counter()
        self.closed = False
        first = 1
        #: jobs the last daemon was running when it stopped (from the journal)
        self.interrupted: list[Job] = []
        if journal is not None:
            for rec in journal.restored:
                self._history.append(Job.from_journal(rec))
            first = journal.next_id
            self.interrupted = [j for j in self._history if j.id in journal.interrupted]
            self.states["interrupted"] += len(self.interrupted)
        self._ids = itertools.count(first)
        self._jobs: dict[int, Job] = {j.id: j for j in self._history}

    @property
    def current(self) -> Job | None:
        return self._current

    @property
    def stuck(self) -> Job | None:
        """The given-up job whose worker has not come back (None: none)."""
        return self._stuck

    def _stuck_error(self, job: Job) -> RequestError:
        return RequestError(
            503,
            f"job {job.id} ({job.kind}) is stuck: its worker did not return within "
            f"{self.abort_grace_s:g} s of the abort (a blocked camera read, policy query or "
            "driver call); the robot was told to hold and is holding. Motion is refused until "
            "the worker returns; if it does not, restart the daemon",
            {"Retry-After": "5"},
        )

    def submit(self, kind: str, params: dict[str, Any]) -> Job:
        """Start a motion job, or RequestError: 503 (loading, closing, a stuck worker), 409
        (busy, or the session refuses it in its current state), 422 (never possible here)."""
        given_up = self._reap()
        with self._lock:
            if self.closed:
                raise RequestError(503, "the daemon is shutting down")
            if self.session is None:
                raise RequestError(503, "the model is still loading", {"Retry-After": "1"})
            if self._stuck is not None:
                raise self._stuck_error(self._stuck)
            if self._current is not None:
                raise RequestError(409, f"busy with job {self._current.id} ({self._current.kind})")
            name = "check_subtask" if kind == "subtask" else "check_trial"
            check = getattr(self.session, name, None)
            if callable(check):
                try:
                    check(**params)
                except ValueError as e:
                    raise RequestError(getattr(e, "status", 409), str(e)) from e
            job = Job(next(self._ids), kind, params)
            self._current = job
            self._jobs[job.id] = job
        self._journal_end(given_up)
        if self.journal is not None:
            self.journal.start(job)
        log.info("job start", extra={"fields": {"job": job.id, "kind": kind, "params": params}})
        threading.Thread(target=self._run, args=(job,), name=f"job-{job.id}", daemon=True).start()
        return job

    def _run(self, job: Job) -> None:
        session = self.session
        run = session.run_trial if job.kind == "trial" else session.run_subtask
        try:
            out = run(**job.params, abort=job.abort)
            state, result, error = (
                "done",
                jsonable(out if isinstance(out, dict) else {"result": out}),
                None,
            )
        except Exception as e:
            state, result, error = "error", None, f"{type(e).__name__}: {e}"
            log.exception("job failed", extra={"fields": {"job": job.id}})
        with self._lock:
            late = job.given_up
            if late:
                if self._stuck is job:
                    self._stuck = None
            else:
                job.state, job.result, job.error = state, result, error
                job.ended = time.time()
                self._finish_locked(job)
        if late:
            log.warning(
                "stuck job's worker returned; motion is accepted again",
                extra={"fields": {"job": job.id, "returned": state}},
            )
            return
        self._journal_end(job)
        job.done.set()
        log.info(
            "job end",
            extra={
                "fields": {
                    "job": job.id,
                    "state": job.state,
                    "aborted": job.abort.is_set(),
                    "seconds": round((job.ended or time.time()) - job.started, 3),
                }
            },
        )

    def _finish_locked(self, job: Job) -> None:
        if self._current is job:
            self._current = None
        self._history.append(job)
        self.states[job.state] += 1
        if job.abort.is_set():
            self.states["aborted"] += 1
        self._jobs = {j.id: j for j in self._history}
        if self._current is not None:
            self._jobs[self._current.id] = self._current

    def _journal_end(self, job: Job | None) -> None:
        if job is not None and self.journal is not None:
            self.journal.end(job)

    def _reap(self) -> Job | None:
        """Give up the running job if its abort is older than the grace; the job given up."""
        with self._lock:
            job = self._current
            if (
                job is None
                or job.aborted_at is None
                or time.monotonic() - job.aborted_at < self.abort_grace_s
            ):
                return None
            job.given_up = True
            job.state = "error"
            job.error = (
                f"the worker did not return within {self.abort_grace_s:g} s of the abort "
                "(blocked in a camera read, a policy query or a driver call); the robot was "
                "told to hold"
            )
            job.ended = time.time()
            self._stuck = job
            self.states["given_up"] += 1
            self._finish_locked(job)
        job.done.set()
        log.error(
            "job given up: its worker is stuck; the robot was told to hold",
            extra={"fields": {"job": job.id, "grace_s": self.abort_grace_s}},
        )
        return job

    def reap(self) -> None:
        """Give up a job whose worker outlived its abort's grace (run by a timer)."""
        self._journal_end(self._reap())

    def abort_job(self, job: Job) -> None:
        """Set the job's abort and tell the session to hold, from this (the caller's) thread."""
        first = not job.abort.is_set()
        job.abort.set()
        if job.aborted_at is None:
            job.aborted_at = time.monotonic()
        self.hold()
        if first:
            timer = threading.Timer(self.abort_grace_s + 0.01, self.reap)
            timer.daemon = True
            timer.start()

    def hold(self) -> None:
        if self.session is None:
            return
        try:
            self.session.abort()
        except Exception:
            log.exception("session.abort() failed")

    def abort(self) -> dict[str, Any]:
        with self._lock:
            job = self._current
            stuck = self._stuck
        if job is not None:
            self.abort_job(job)
            log.warning("abort requested", extra={"fields": {"job": job.id}})
        elif stuck is not None:  # the stuck worker may still be driving something: hold again
            self.hold()
            log.warning("abort requested while a job is stuck", extra={"fields": {"job": stuck.id}})
        return {"aborted": job is not None, "job": None if job is None else job.id}

    def close(self) -> tuple[bool, Job | None]:
        """Refuse new jobs from now on. Returns (first call?, the running job or None)."""
        with self._lock:
            first = not self.closed
            self.closed = True
            return first, self._current

    def give_up(self, job: Job) -> None:
        """At shutdown: give up ``job`` now if it is still running after its abort."""
        if job.aborted_at is not None:
            job.aborted_at = min(job.aborted_at, time.monotonic() - self.abort_grace_s)
        self.reap()

    def job(self, job_id: int) -> Job | None:
        self._reap_soon()
        with self._lock:
            return self._jobs.get(job_id)

    def jobs(self) -> list[dict[str, Any]]:
        self._reap_soon()
        with self._lock:
            jobs = list(self._history) + ([self._current] if self._current else [])
        return [j.to_dict() for j in jobs]

    def _reap_soon(self) -> None:
        """What a reader sees is never older than the timer's decision would make it."""
        self._journal_end(self._reap())

    def views(self) -> tuple[dict | None, dict | None, dict[str, int], dict | None]:
        """(current job, last finished job, outcome counts, stuck job) for /status, /metrics."""
        self._reap_soon()
        with self._lock:
            current = self._current.to_dict() if self._current else None
            last = self._history[-1].to_dict() if self._history else None
            stuck = None
            if self._stuck is not None:
                j = self._stuck
                stuck = {
                    "job": j.id,
                    "kind": j.kind,
                    "since_s": round(time.monotonic() - (j.aborted_at or time.monotonic()), 3),
                    "error": j.error,
                }
            return current, last, dict(self.states), stuck
