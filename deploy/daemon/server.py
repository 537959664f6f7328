"""The daemon: a bound HTTP server, the job runner, and the process lifecycle (``serve``).

The socket is bound first and answers ``/health`` and ``/abort`` while the session (model,
backend) is still being built, so a taken port fails before the model loads, and a supervisor
sees the daemon alive during a slow load. Motion requests get 503 until the session is attached.

Shutdown (SIGTERM, SIGINT, ``Daemon.close``) holds first: the running job's abort is set and
``session.abort()`` is called from the shutting-down thread, then the job gets
``abort_grace_s`` to return (a stuck worker is given up, not waited for), then
``session.close()`` runs with ``shutdown_timeout_s`` to finish.
"""

from __future__ import annotations

import logging
import resource
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, Protocol

from deploy.daemon.config import ServeConfig, check_bind
from deploy.daemon.http import Handler, Server
from deploy.daemon.jobs import JobRunner, jsonable
from deploy.daemon.journal import Journal
from deploy.daemon.logs import configure_logging

log = logging.getLogger(__name__)


class BindError(OSError):
    """The daemon cannot listen on its address (taken port, unknown host, no permission)."""


class Session(Protocol):
    """What the daemon drives (the contract: ``deploy.daemon`` and docs/DEPLOY.md)."""

    def run_trial(self, **params: Any) -> dict: ...

    def run_subtask(self, **params: Any) -> dict: ...

    def abort(self) -> None: ...

    def status(self) -> dict: ...

    def metrics(self) -> dict: ...


class Daemon:
    """The HTTP server, the job runner and the shutdown logic. ``serve()`` wraps it for the CLI;
    tests use it directly (``start()`` in a thread, ``close()``).

    ``session`` may be None and attached later (``attach``): until then the daemon answers
    ``/health`` (``"ready": false``) and ``/abort``, and refuses motion with 503.
    Binding happens here: an address in use raises ``OSError`` at once.
    """

    def __init__(self, cfg: ServeConfig, session: Session | None = None) -> None:
        check_bind(cfg)
        self.cfg = cfg
        self._lock = threading.Lock()
        self._requests: Counter[str] = Counter()
        self._events: Counter[str] = Counter()
        self._started = time.time()
        self._thread: threading.Thread | None = None
        handler = type("IVSHandler", (Handler,), {"daemon": self})
        try:
            self.server = Server((cfg.host, cfg.port), handler, self)
        except OSError as e:
            raise BindError(f"cannot listen on {cfg.host}:{cfg.port}: {e.strerror or e}") from e
        try:
            folder = cfg.journal_dir
            self.journal = Journal(folder, cfg.history) if folder else None
        except BaseException:
            self.server.server_close()
            raise
        self.runner = JobRunner(cfg.history, cfg.abort_grace_s, self.journal)
        if session is not None:
            self.attach(session)

    @property
    def session(self) -> Session | None:
        return self.runner.session

    def attach(self, session: Session) -> None:
        """The session is built: motion requests are served from now on. If the last daemon
        was stopped mid-job (the journal says so), the session is told that what the jaws hold
        is unknown (``jaws_unknown``, optional)."""
        mark = getattr(session, "jaws_unknown", None)
        if self.runner.interrupted and callable(mark):
            j = self.runner.interrupted[-1]
            mark(f"the last daemon was stopped during job {j.id} ({j.kind}) and restarted")
        self.runner.session = session
        log.info("session ready")

    @property
    def address(self) -> tuple[str, int]:
        host, port = self.server.server_address[:2]
        return str(host), int(port)

    @property
    def url(self) -> str:
        host, port = self.address
        return f"http://{host}:{port}"

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> Daemon:
        """Serve in a background thread."""
        self._thread = threading.Thread(
            target=self.server.serve_forever,
            kwargs={"poll_interval": 0.1},
            name="ivs-daemon",
            daemon=True,
        )
        self._thread.start()
        log.info("listening", extra={"fields": {"host": self.address[0], "port": self.address[1]}})
        return self

    def close(self, reason: str = "shutdown") -> None:
        """Hold first (abort the running job, ``session.abort()`` from this thread), give the
        job ``abort_grace_s`` to return, close the session (robot holding), stop serving."""
        first, job = self.runner.close()
        if not first:
            return
        log.info("shutting down", extra={"fields": {"reason": reason}})
        if job is not None:
            self.runner.abort_job(job)  # the robot is told to hold before anything else
            wait = min(self.cfg.abort_grace_s, self.cfg.shutdown_timeout_s)
            if not job.done.wait(wait):
                self.runner.give_up(job)
                log.error(
                    "job did not stop in time; shutting down without it",
                    extra={"fields": {"job": job.id, "waited_s": wait}},
                )
        elif self.runner.stuck is not None:
            self.runner.hold()
        self._close_session()
        if self._thread is not None:
            self.server.shutdown()
            self._thread.join(timeout=2.0)
        self.server.server_close()
        if self.journal is not None:
            self.journal.close()
        log.info("shutdown complete; robot left holding", extra={"fields": {"reason": reason}})

    def _close_session(self) -> None:
        """``session.close()`` (hold, disconnect), given ``shutdown_timeout_s`` to return: a
        driver that blocks cannot keep the process from exiting."""
        close = getattr(self.session, "close", None)
        if not callable(close):
            return

        def run() -> None:
            try:
                close()
            except Exception:
                log.exception("session.close() failed")

        t = threading.Thread(target=run, name="session-close", daemon=True)
        t.start()
        t.join(self.cfg.shutdown_timeout_s)
        if t.is_alive():
            log.error(
                "session.close() did not return in time",
                extra={"fields": {"timeout_s": self.cfg.shutdown_timeout_s}},
            )

    # --- jobs (kept as methods for callers of the single-module daemon) -------------------
    def submit(self, kind: str, params: dict[str, Any]):
        return self.runner.submit(kind, params)

    def abort(self) -> dict[str, Any]:
        return self.runner.abort()

    def jobs(self) -> list[dict[str, Any]]:
        return self.runner.jobs()

    # --- read-only views ------------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        return {
            "ok": True,
            "ready": self.session is not None,
            "busy": self.runner.current is not None,
            "stuck": self.runner.stuck is not None,
            "uptime_s": self.uptime(),
        }

    def uptime(self) -> float:
        return time.time() - self._started

    def status(self) -> dict[str, Any]:
        current, last, _, stuck = self.runner.views()
        session = self.session
        return {
            "daemon": {
                "busy": current is not None,
                "ready": session is not None,
                "current": current,
                "last": last,
                "stuck": stuck,
            },
            "session": None if session is None else jsonable(session.status()),
        }

    def metrics(self) -> dict[str, Any]:
        _, _, jobs, _ = self.runner.views()
        with self._lock:
            requests, events = dict(self._requests), dict(self._events)
        events["pending"] = self.server.reception.pending
        session = self.session
        return {
            "daemon": {
                "uptime_s": self.uptime(),
                "responses": requests,
                "jobs": jobs,
                "connections": events,
            },
            "session": None if session is None else jsonable(session.metrics()),
        }

    def count(self, status: int) -> None:
        with self._lock:
            self._requests[str(status)] += 1

    def count_event(self, name: str) -> None:
        """Connection events for /metrics: client_gone, request_timeout, over_capacity, ..."""
        with self._lock:
            self._events[name] += 1


def serve(
    cfg: ServeConfig,
    session: Session | None = None,
    *,
    build: Callable[[], Session] | None = None,
    install_logging: bool = True,
) -> int:
    """Run the daemon until SIGTERM/SIGINT; return the process exit status (0 on a clean stop).

    Pass a built ``session``, or ``build`` (called after the socket is bound, while ``/health``
    and ``/abort`` already answer). A bind failure raises ``OSError`` before ``build`` runs; an
    exception from ``build`` shuts the daemon down and propagates.
    """
    if (session is None) == (build is None):
        raise ValueError("serve() needs exactly one of session= or build=")
    if install_logging:
        configure_logging(cfg)
    _raise_fd_limit(cfg)
    daemon = Daemon(cfg, session)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal", extra={"fields": {"signal": signal.Signals(signum).name}})
        stop.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        daemon.start()
        if build is not None:
            t0 = time.monotonic()
            daemon.attach(build())
            log.info("session built", extra={"fields": {"s": round(time.monotonic() - t0, 2)}})
        while not stop.wait(0.5):
            pass
    finally:
        daemon.close("signal" if stop.is_set() else "error")
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _raise_fd_limit(cfg: ServeConfig) -> None:
    """Room for every pending connection and worker: raise the soft descriptor limit towards
    the hard one (a service's soft limit is often 1024)."""
    need = cfg.max_pending + cfg.max_connections + cfg.reserve_connections + 256
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= need:
        return
    target = need if hard == resource.RLIM_INFINITY else min(need, hard)
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    except (ValueError, OSError) as e:  # pragma: no cover - depends on the host
        log.warning("cannot raise the descriptor limit", extra={"fields": {"error": str(e)}})
    if target < need:
        log.warning(
            "descriptor limit below what max_pending needs: raise LimitNOFILE",
            extra={"fields": {"limit": target, "need": need}},
        )
