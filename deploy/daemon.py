"""The robot-PC daemon: a small local HTTP/JSON control API around a loaded IVS session.

Endpoints (all answers are JSON; errors are ``{"error": message}`` with a 4xx/5xx status):

    GET  /health            liveness: {"ok": true, "busy": bool, "uptime_s": s}
    GET  /status            daemon state (current and last job) + session.status()
    GET  /metrics           request/job counters + session.metrics()
    GET  /jobs, /jobs/<id>  recent motion jobs and their results
    POST /trial   {"seed": int, "wait": bool?}                      run one trial
    POST /subtask {"kind": "pick"|"place", "peg": int?, "block": int?, "wait": bool?}
    POST /abort   {}        stop the running job within one control tick (robot holds)

Motion requests are serialised: one job at a time, in a worker thread, so ``/abort`` is answered
at once; a second motion request while one runs gets 409. POSTs return 202 with the job record,
or 200 with the finished job when ``"wait": true``.

Safety of the API itself:

- binds 127.0.0.1 by default; binding any other address requires a token, and every request
  must then carry ``Authorization: Bearer <token>``; the daemon refuses to start otherwise;
- POST bodies must be ``application/json`` (so a web page cannot forge one without a CORS
  preflight, which is never granted) and, on loopback, the Host header must be a loopback name
  (DNS-rebinding guard);
- malformed JSON, unknown fields, wrong types (bools are not ints, floats are not ids, no
  NaN) and out-of-range values get a 4xx naming the field; the session is not called, so the
  robot never moves on a bad request; handler errors are 500s, never a crash;
- structured JSON-lines logs; SIGTERM/SIGINT shut down cleanly: the running job is aborted, the
  session's ``close()`` leaves the robot holding.

The session (the lead's real one, or a fake in tests) must provide::

    run_trial(*, seed: int, abort: threading.Event) -> dict
    run_subtask(*, kind: str, peg: int | None, block: int | None, abort: threading.Event) -> dict
    abort() -> None        # called on /abort and at shutdown, besides setting the job's event
    status() -> dict
    metrics() -> dict
    close() -> None        # optional; called once at shutdown; must leave the robot holding

``abort`` is a fresh Event per job; the session passes it to every motion loop
(``run_correction(..., abort=abort)``, coarse moves) so an abort also catches a job that has not
reached its first tick yet.
"""

from __future__ import annotations

import argparse
import contextlib
import hmac
import importlib
import ipaddress
import itertools
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Protocol

log = logging.getLogger(__name__)

TOKEN_ENV = "IVS_DEPLOY_TOKEN"
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1", "[::1]")


class Session(Protocol):
    """What the daemon drives (see the module docstring for the contract)."""

    def run_trial(self, **params: Any) -> dict: ...

    def run_subtask(self, **params: Any) -> dict: ...

    def abort(self) -> None: ...

    def status(self) -> dict: ...

    def metrics(self) -> dict: ...


@dataclass(frozen=True)
class ServeConfig:
    """Daemon settings (the session is built separately, from the model and backend options)."""

    host: str = "127.0.0.1"  # bind address; anything but loopback needs a token
    port: int = 8765  # TCP port (0: any free port)
    token: str | None = None  # bearer token; required off loopback
    max_body_bytes: int = 16 * 1024  # larger request bodies get 413
    request_timeout_s: float = 10.0  # socket timeout per request (slow clients are dropped)
    wait_timeout_s: float = 600.0  # longest a "wait": true request blocks
    shutdown_timeout_s: float = 5.0  # how long shutdown waits for an aborted job to return
    n_pegs: int = 12  # valid peg ids are 0..n_pegs-1
    n_blocks: int = 6  # valid block ids are 0..n_blocks-1
    max_seed: int = 2**31 - 1  # valid seeds are 0..max_seed
    history: int = 50  # finished jobs kept for /jobs
    log_json: bool = True  # serve(): JSON-lines logs on stderr (or log_file)
    log_file: str | None = None  # serve(): append logs here instead of stderr
    log_level: str = "INFO"

    def __post_init__(self) -> None:
        if not (0 <= self.port <= 65535):
            raise ValueError(f"port must be 0..65535, got {self.port}")
        if self.token is not None and len(self.token) < 16:
            raise ValueError("the token must be at least 16 characters")
        if self.max_body_bytes < 2:
            raise ValueError("max_body_bytes must be >= 2")


class DaemonConfigError(ValueError):
    """The daemon refuses to start with this configuration."""


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(cfg: ServeConfig) -> None:
    """Refuse to listen beyond loopback without a token."""
    if not is_loopback(cfg.host) and not cfg.token:
        raise DaemonConfigError(
            f"refusing to bind {cfg.host!r} without a token: set {TOKEN_ENV} or --token-file, "
            "or bind 127.0.0.1"
        )


# --- request validation -----------------------------------------------------------------------


class RequestError(Exception):
    """A request the daemon will not act on; carries the HTTP status."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d: dict[str, Any] = {}
    for k, v in pairs:
        if k in d:
            raise ValueError(f"duplicate field {k!r}")
        d[k] = v
    return d


def parse_body(raw: bytes) -> dict[str, Any]:
    """Parse a request body into a dict (empty body -> {}); RequestError(400) otherwise."""
    if not raw.strip():
        return {}
    try:
        text = raw.decode("utf-8")
        value = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_no_duplicates)
    except (UnicodeDecodeError, ValueError) as e:
        raise RequestError(400, f"malformed JSON body: {e}") from e
    if not isinstance(value, dict):
        raise RequestError(400, f"the body must be a JSON object, got {type(value).__name__}")
    return value


def _int_field(body: dict, name: str, lo: int, hi: int, required: bool) -> int | None:
    if name not in body or body[name] is None:
        if required:
            raise RequestError(400, f"'{name}' is required")
        return None
    v = body[name]
    if isinstance(v, bool) or not isinstance(v, int):
        raise RequestError(400, f"'{name}' must be an integer, got {json.dumps(v)}")
    if not lo <= v <= hi:
        raise RequestError(422, f"'{name}' must be in {lo}..{hi}, got {v}")
    return v


def _bool_field(body: dict, name: str) -> bool:
    v = body.get(name, False)
    if not isinstance(v, bool):
        raise RequestError(400, f"'{name}' must be true or false, got {json.dumps(v)}")
    return v


def _only(body: dict, allowed: set[str]) -> None:
    unknown = sorted(set(body) - allowed)
    if unknown:
        raise RequestError(400, f"unknown field(s) {unknown}; allowed: {sorted(allowed)}")


def validate_trial(body: dict, cfg: ServeConfig) -> dict[str, Any]:
    _only(body, {"seed", "wait"})
    return {"seed": _int_field(body, "seed", 0, cfg.max_seed, required=True)}


def validate_subtask(body: dict, cfg: ServeConfig) -> dict[str, Any]:
    _only(body, {"kind", "peg", "block", "wait"})
    kind = body.get("kind")
    if kind not in ("pick", "place"):
        raise RequestError(400, f'\'kind\' must be "pick" or "place", got {json.dumps(kind)}')
    peg = _int_field(body, "peg", 0, cfg.n_pegs - 1, required=kind == "place")
    block = _int_field(body, "block", 0, cfg.n_blocks - 1, required=False)
    if kind == "pick" and peg is None and block is None:
        raise RequestError(400, "a pick needs 'block' or 'peg' (the peg the block sits on)")
    return {"kind": kind, "peg": peg, "block": block}


# --- jobs -------------------------------------------------------------------------------------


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


def _jsonable(value: Any) -> Any:
    """``value`` made strict-JSON-serialisable: unknown objects become strings, NaN/Inf null."""
    return _finite(json.loads(json.dumps(value, default=str)))


class Daemon:
    """The HTTP server, the job runner and the shutdown logic. ``serve()`` wraps it for the CLI;
    tests use it directly (``start()`` in a thread, ``close()``)."""

    def __init__(self, cfg: ServeConfig, session: Session) -> None:
        check_bind(cfg)
        self.cfg = cfg
        self.session = session
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._current: Job | None = None
        self._history: deque[Job] = deque(maxlen=cfg.history)
        self._jobs: dict[int, Job] = {}
        self._requests: Counter[str] = Counter()
        self._job_states: Counter[str] = Counter()
        self._started = time.time()
        self._closed = False
        self._thread: threading.Thread | None = None
        handler = type(
            "IVSHandler", (_Handler,), {"daemon": self, "timeout": cfg.request_timeout_s}
        )
        self.server = ThreadingHTTPServer((cfg.host, cfg.port), handler)
        self.server.daemon_threads = True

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
        """Serve in a background thread (for tests and embedding)."""
        self._thread = threading.Thread(
            target=self.server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True
        )
        self._thread.start()
        log.info("listening", extra={"fields": {"host": self.address[0], "port": self.address[1]}})
        return self

    def serve_forever(self) -> None:
        log.info("listening", extra={"fields": {"host": self.address[0], "port": self.address[1]}})
        self.server.serve_forever(poll_interval=0.2)

    def close(self, reason: str = "shutdown") -> None:
        """Abort any running job, wait for it, close the session (robot holding), stop serving.
        Must not run on the thread inside ``serve_forever``."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            job = self._current
        log.info("shutting down", extra={"fields": {"reason": reason}})
        if job is not None:
            self._abort_job(job)
            if not job.done.wait(self.cfg.shutdown_timeout_s):
                log.error(
                    "job did not stop in time",
                    extra={"fields": {"job": job.id, "timeout_s": self.cfg.shutdown_timeout_s}},
                )
        close = getattr(self.session, "close", None)
        try:
            if callable(close):
                close()
        except Exception:
            log.exception("session.close() failed")
        if self._thread is not None:
            self.server.shutdown()
            self._thread.join(timeout=2.0)
        self.server.server_close()
        log.info("shutdown complete; robot left holding", extra={"fields": {"reason": reason}})

    # --- jobs --------------------------------------------------------------------------------
    def submit(self, kind: str, params: dict[str, Any]) -> Job:
        """Start a motion job, or RequestError(409) if one is running."""
        with self._lock:
            if self._closed:
                raise RequestError(503, "the daemon is shutting down")
            if self._current is not None:
                raise RequestError(409, f"busy with job {self._current.id} ({self._current.kind})")
            job = Job(next(self._ids), kind, params)
            self._current = job
            self._jobs[job.id] = job
        log.info("job start", extra={"fields": {"job": job.id, "kind": kind, "params": params}})
        threading.Thread(target=self._run, args=(job,), name=f"job-{job.id}", daemon=True).start()
        return job

    def _run(self, job: Job) -> None:
        run = self.session.run_trial if job.kind == "trial" else self.session.run_subtask
        try:
            result = run(**job.params, abort=job.abort)
            job.result = _jsonable(result if isinstance(result, dict) else {"result": result})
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
                self._job_states[job.state] += 1
                if job.abort.is_set():
                    self._job_states["aborted"] += 1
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

    def _abort_job(self, job: Job) -> None:
        job.abort.set()
        try:
            self.session.abort()
        except Exception:
            log.exception("session.abort() failed")

    def abort(self) -> dict[str, Any]:
        with self._lock:
            job = self._current
        if job is not None:
            self._abort_job(job)
            log.warning("abort requested", extra={"fields": {"job": job.id}})
        return {"aborted": job is not None, "job": None if job is None else job.id}

    # --- read-only views ------------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        return {"ok": True, "busy": self._current is not None, "uptime_s": self.uptime()}

    def uptime(self) -> float:
        return time.time() - self._started

    def status(self) -> dict[str, Any]:
        with self._lock:
            current = self._current.to_dict() if self._current else None
            last = self._history[-1].to_dict() if self._history else None
        return {
            "daemon": {"busy": current is not None, "current": current, "last": last},
            "session": _jsonable(self.session.status()),
        }

    def metrics(self) -> dict[str, Any]:
        with self._lock:
            requests = dict(self._requests)
            jobs = dict(self._job_states)
        return {
            "daemon": {"uptime_s": self.uptime(), "responses": requests, "jobs": jobs},
            "session": _jsonable(self.session.metrics()),
        }

    def job(self, job_id: int) -> Job | None:
        with self._lock:
            return self._jobs.get(job_id)

    def jobs(self) -> list[dict[str, Any]]:
        with self._lock:
            jobs = list(self._history) + ([self._current] if self._current else [])
        return [j.to_dict() for j in jobs]

    def count(self, status: int) -> None:
        with self._lock:
            self._requests[str(status)] += 1


class _Handler(BaseHTTPRequestHandler):
    """Routes requests to the daemon; never lets an exception escape."""

    daemon: Daemon  # set on the subclass made per Daemon
    server_version = "ivs-deploy/1"
    sys_version = ""

    # --- plumbing --------------------------------------------------------------------------
    def log_message(self, format: str, *args: Any) -> None:  # silence the stdlib's stderr log
        pass

    def _send(self, status: int, body: dict[str, Any], headers: dict[str, str] | None = None):
        data = (json.dumps(body, allow_nan=False, default=str) + "\n").encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(data)
        self.daemon.count(status)
        log.info(
            "request",
            extra={
                "fields": {
                    "method": self.command,
                    "path": self.path,
                    "status": status,
                    "ms": round((time.perf_counter() - self._t0) * 1e3, 2),
                    "client": self.client_address[0],
                }
            },
        )

    def _check_access(self) -> None:
        cfg = self.daemon.cfg
        if cfg.token:
            got = self.headers.get("Authorization", "")
            want = f"Bearer {cfg.token}"
            if not hmac.compare_digest(got.encode(), want.encode()):
                raise RequestError(401, "missing or wrong bearer token")
        elif is_loopback(cfg.host):
            host = (self.headers.get("Host") or "").strip()
            name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
            if host and name not in LOOPBACK_NAMES:
                raise RequestError(403, f"Host {host!r} is not a loopback name")

    def _body(self) -> dict[str, Any]:
        if self.headers.get("Transfer-Encoding"):
            raise RequestError(411, "send a Content-Length (chunked bodies are not accepted)")
        length_header = self.headers.get("Content-Length")
        try:
            length = int(length_header) if length_header is not None else 0
        except ValueError as e:
            raise RequestError(400, "bad Content-Length") from e
        if length < 0:
            raise RequestError(400, "bad Content-Length")
        if length > self.daemon.cfg.max_body_bytes:
            self.close_connection = True
            raise RequestError(413, f"body over {self.daemon.cfg.max_body_bytes} bytes")
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if length and ctype != "application/json":
            raise RequestError(415, "POST bodies must be Content-Type: application/json")
        return parse_body(self.rfile.read(length) if length else b"")

    def _handle(self, route: Callable[[], tuple[int, dict[str, Any]]]) -> None:
        self._t0 = time.perf_counter()
        try:
            self._check_access()
            status, body = route()
            self._send(status, body)
        except RequestError as e:
            headers = {"WWW-Authenticate": "Bearer"} if e.status == 401 else None
            self._send(e.status, {"error": e.message}, headers)
        except Exception as e:  # a bug here must not take the daemon down
            log.exception("request handler failed")
            with contextlib.suppress(Exception):
                self._send(500, {"error": f"internal error: {type(e).__name__}: {e}"})

    # --- routes ----------------------------------------------------------------------------
    def do_GET(self) -> None:  # noqa: N802
        self._handle(self._get)

    def do_HEAD(self) -> None:  # noqa: N802
        self._handle(self._get)

    def do_POST(self) -> None:  # noqa: N802
        self._handle(self._post)

    def _not_allowed(self) -> None:
        def route() -> tuple[int, dict[str, Any]]:
            raise RequestError(405, f"method {self.command} not allowed")

        self._handle(route)

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _not_allowed

    def _path(self) -> str:
        return self.path.split("?", 1)[0].rstrip("/") or "/"

    def _get(self) -> tuple[int, dict[str, Any]]:
        path = self._path()
        d = self.daemon
        if path == "/health":
            return 200, d.health()
        if path == "/status":
            return 200, d.status()
        if path == "/metrics":
            return 200, d.metrics()
        if path == "/jobs":
            return 200, {"jobs": d.jobs()}
        if path.startswith("/jobs/"):
            tail = path[len("/jobs/") :]
            job = d.job(int(tail)) if tail.isdigit() else None
            if job is None:
                raise RequestError(404, f"no job {tail!r}")
            return 200, job.to_dict()
        if path in ("/trial", "/subtask", "/abort"):
            raise RequestError(405, f"{path} takes POST")
        raise RequestError(404, f"no such endpoint {path!r}")

    def _post(self) -> tuple[int, dict[str, Any]]:
        path = self._path()
        d = self.daemon
        if path not in ("/trial", "/subtask", "/abort"):
            if path in ("/health", "/status", "/metrics", "/jobs"):
                raise RequestError(405, f"{path} takes GET")
            raise RequestError(404, f"no such endpoint {path!r}")
        body = self._body()
        if path == "/abort":
            _only(body, set())
            return 200, d.abort()
        if path == "/trial":
            kind, params = "trial", validate_trial(body, d.cfg)
        else:
            kind, params = "subtask", validate_subtask(body, d.cfg)
        wait = _bool_field(body, "wait")
        job = d.submit(kind, params)
        if wait and job.done.wait(d.cfg.wait_timeout_s):
            return 200, job.to_dict()
        return 202, job.to_dict()


# --- logging, signals, entry point ------------------------------------------------------------


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, msg, and the record's ``fields`` extra."""

    def format(self, record: logging.LogRecord) -> str:
        d: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        fields = getattr(record, "fields", None)
        if isinstance(fields, dict):
            d.update(fields)
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


def configure_logging(cfg: ServeConfig) -> None:
    """Root logging for the daemon process: JSON lines (or plain text) to stderr or a file."""
    handler: logging.Handler = (
        logging.FileHandler(cfg.log_file) if cfg.log_file else logging.StreamHandler(sys.stderr)
    )
    handler.setFormatter(
        JsonFormatter()
        if cfg.log_json
        else logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    )
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(cfg.log_level.upper())


def serve(cfg: ServeConfig, session: Session, install_logging: bool = True) -> int:
    """Run the daemon until SIGTERM/SIGINT; return the process exit status (0 on a clean stop).

    The session must already be built (model loaded and warmed up, backend connected).
    """
    if install_logging:
        configure_logging(cfg)
    daemon = Daemon(cfg, session)

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal", extra={"fields": {"signal": signal.Signals(signum).name}})
        # server.shutdown() blocks until serve_forever returns: call it from another thread
        threading.Thread(target=daemon.server.shutdown, daemon=True).start()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        daemon.serve_forever()
    finally:
        daemon.close("signal")
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _read_token(args: argparse.Namespace) -> str | None:
    if getattr(args, "token_file", None):
        token = Path(args.token_file).read_text().strip()
        if not token:
            raise DaemonConfigError(f"token file {args.token_file} is empty")
        return token
    return os.environ.get(TOKEN_ENV) or None


#: ``args -> session``: builds the loaded, connected session from the serve options.
SessionFactory = Callable[[argparse.Namespace], Session]
#: Where ``cmd_serve`` looks for the session builder when none is injected.
DEFAULT_SESSION_FACTORY = "deploy.session:build_session"


def add_serve_args(
    parser: Any,
    session_factory: SessionFactory | None = None,
) -> argparse.ArgumentParser:
    """Add ``ivs-deploy serve`` to a CLI.

    ``parser`` is either the CLI's subparsers action (a ``serve`` subcommand is created) or an
    ``ArgumentParser`` (the options are added to it). The options: the daemon's (``--host``,
    ``--port``, ``--token-file``, logs, id ranges), the model's (``--model``, ``--ensemble-size``,
    ``--threads``, ``--omega``, ``--kappa``), the backend (``--backend sim|dvrk``, ``--instrument``,
    ``--sim-seed``) and the dVRK hardware (``deploy.dvrk.add_hardware_args``). ``args.func`` is
    set to ``cmd_serve``, which builds the session with ``session_factory(args)`` (default:
    ``deploy.session.build_session``) and runs ``serve``.
    """
    from deploy.dvrk import add_hardware_args

    if isinstance(parser, argparse._SubParsersAction):
        parser = parser.add_parser(
            "serve",
            help="run the robot-PC daemon (HTTP/JSON control API on 127.0.0.1)",
            description="Load the model once, connect the backend, serve the control API.",
        )
    m = parser.add_argument_group("model")
    m.add_argument("--model", required=True, help="the exported ONNX ensemble")
    m.add_argument("--ensemble-size", type=int, default=None, help="use the first K members")
    m.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")
    m.add_argument("--omega", type=float, default=None, help="termination threshold override")
    m.add_argument("--kappa", type=int, default=None, help="members that must agree override")
    b = parser.add_argument_group("backend")
    b.add_argument("--backend", choices=["sim", "dvrk"], default="sim", help="robot + camera")
    b.add_argument("--instrument", default="A", help="sim: profile name or TOML path")
    b.add_argument("--sim-seed", type=int, default=0, help="sim: seed of the first scene")
    add_hardware_args(parser)
    g = parser.add_argument_group("daemon")
    g.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    g.add_argument("--port", type=int, default=8765, help="TCP port (default 8765)")
    g.add_argument(
        "--token-file",
        default=None,
        help=f"file holding the bearer token (else ${TOKEN_ENV}); required off loopback",
    )
    g.add_argument("--log-file", default=None, help="append JSON-lines logs here (else stderr)")
    g.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    g.add_argument("--plain-logs", action="store_true", help="human-readable logs, not JSON")
    g.add_argument("--n-pegs", type=int, default=12, help="valid peg ids 0..N-1")
    g.add_argument("--n-blocks", type=int, default=6, help="valid block ids 0..N-1")
    parser.set_defaults(func=cmd_serve, session_factory=session_factory)
    return parser


def serve_config_from_args(args: argparse.Namespace) -> ServeConfig:
    """The ``ServeConfig`` for options added by ``add_serve_args``."""
    return ServeConfig(
        host=args.host,
        port=args.port,
        token=_read_token(args),
        log_file=args.log_file,
        log_level=args.log_level,
        log_json=not args.plain_logs,
        n_pegs=args.n_pegs,
        n_blocks=args.n_blocks,
    )


def _default_session_factory() -> SessionFactory:
    module, _, name = DEFAULT_SESSION_FACTORY.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ImportError(
            f"no session implementation: {DEFAULT_SESSION_FACTORY} is missing ({e}); "
            "pass session_factory= to add_serve_args"
        ) from e


def cmd_serve(args: argparse.Namespace) -> int:
    """``ivs-deploy serve``: validate the daemon options first (a bad bind refuses before the
    model loads or the robot connects), build the session, serve until SIGTERM."""
    cfg = serve_config_from_args(args)
    check_bind(cfg)
    factory = getattr(args, "session_factory", None) or _default_session_factory()
    session = factory(args)
    return serve(cfg, session)
