"""Motion jobs: one at a time, each in a worker thread, each with its own abort event.

``JobRunner.submit`` refuses a second job while one runs (409), and asks the session to vet
the request against its state first (``check_subtask``, optional), so a pick while holding is
refused before anything moves. ``abort`` sets the running job's event and calls
``session.abort()`` (the robot holds); the session's loops check the event every tick.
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


class Job:
    """One motion request run in a worker thread."""

    def __init__(self, job_id: int, kind: str, params: dict[str, Any]) -> None:
        self.id = job_id
        self.kind = kind
        self.params = params
        self.abort = threading.Event()
        self.done = threading.Event()
        self.state = "running"  # running | done | error
        self.started = time.time()
        self.ended: float | None = None
        self.result: Any = None
        self.error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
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

    def __init__(self, history: int) -> None:
        self.session: Any = None  # set once the session is built (None while loading)
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._current: Job | None = None
        self._history: deque[Job] = deque(maxlen=history)
        self._jobs: dict[int, Job] = {}
        self.states: Counter[str] = Counter()
        self.closed = False

    @property
    def current(self) -> Job | None:
        return self._current

    def submit(self, kind: str, params: dict[str, Any]) -> Job:
        """Start a motion job, or RequestError: 503 (loading, closing), 409 (busy, or the
        session refuses it in its current state), 422 (the session cannot do it at all)."""
        with self._lock:
            if self.closed:
                raise RequestError(503, "the daemon is shutting down")
            if self.session is None:
                raise RequestError(503, "the model is still loading", {"Retry-After": "1"})
            if self._current is not None:
                raise RequestError(409, f"busy with job {self._current.id} ({self._current.kind})")
            check = getattr(self.session, "check_subtask", None)
            if kind == "subtask" and callable(check):
                try:
                    check(**params)
                except ValueError as e:
                    raise RequestError(getattr(e, "status", 409), str(e)) from e
            job = Job(next(self._ids), kind, params)
            self._current = job
            self._jobs[job.id] = job
        log.info("job start", extra={"fields": {"job": job.id, "kind": kind, "params": params}})
        threading.Thread(target=self._run, args=(job,), name=f"job-{job.id}", daemon=True).start()
        return job

    def _run(self, job: Job) -> None:
        session = self.session
        run = session.run_trial if job.kind == "trial" else session.run_subtask
        try:
            result = run(**job.params, abort=job.abort)
            job.result = jsonable(result if isinstance(result, dict) else {"result": result})
            job.state = "done"
        except Exception as e:
            job.state = "error"
            job.error = f"{type(e).__name__}: {e}"
            log.exception("job failed", extra={"fields": {"job": job.id}})
        finally:
            job.ended = time.time()
            with self._lock:
                self._current = None
                self._history.append(job)
                self.states[job.state] += 1
                if job.abort.is_set():
                    self.states["aborted"] += 1
                self._jobs = {j.id: j for j in self._history}
            job.done.set()
            log.info(
                "job end",
                extra={
                    "fields": {
                        "job": job.id,
                        "state": job.state,
                        "aborted": job.abort.is_set(),
                        "seconds": round(job.ended - job.started, 3),
                    }
                },
            )

    def abort_job(self, job: Job) -> None:
        job.abort.set()
        if self.session is None:
            return
        try:
            self.session.abort()
        except Exception:
            log.exception("session.abort() failed")

    def abort(self) -> dict[str, Any]:
        with self._lock:
            job = self._current
        if job is not None:
            self.abort_job(job)
            log.warning("abort requested", extra={"fields": {"job": job.id}})
        return {"aborted": job is not None, "job": None if job is None else job.id}

    def close(self) -> tuple[bool, Job | None]:
        """Refuse new jobs from now on. Returns (first call?, the running job or None)."""
        with self._lock:
            first = not self.closed
            self.closed = True
            return first, self._current

    def job(self, job_id: int) -> Job | None:
        with self._lock:
            return self._jobs.get(job_id)

    def jobs(self) -> list[dict[str, Any]]:
        with self._lock:
            jobs = list(self._history) + ([self._current] if self._current else [])
        return [j.to_dict() for j in jobs]

    def views(self) -> tuple[dict | None, dict | None, dict[str, int]]:
        """(current job, last finished job, outcome counts) for /status and /metrics."""
        with self._lock:
            current = self._current.to_dict() if self._current else None
            last = self._history[-1].to_dict() if self._history else None
            return current, last, dict(self.states)
