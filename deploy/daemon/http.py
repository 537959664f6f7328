"""HTTP handling: the listening server (reception, workers, backlog) and the request handler
(routes, access checks, JSON answers).

Properties a hostile client cannot break (tests/deploy/test_daemon_fuzz.py):

- every answer is JSON, including the stdlib's own parse errors; an unsupported method gets 405
  with an ``Allow`` header; a malformed request line, header or body gets a 4xx, never a 5xx;
- a request reaches a worker thread only once it has arrived whole (``deploy.daemon.reception``):
  clients that connect and trickle bytes hold no worker, are cut off with a 408 after
  ``request_deadline_s``, and with a token configured a head without it is answered 401 at once;
- at most ``max_connections`` whole requests are handled at once, and ``reserve_connections``
  more workers are kept for ``GET /health`` and ``POST /abort``; beyond that a quick 503;
- a client that goes away mid-request is counted (``client_gone`` in /metrics), not logged as a
  traceback; request lines are logged at a bounded rate (``deploy.daemon.logs.LogLimiter``).
"""

from __future__ import annotations

import contextlib
import hmac
import io
import json
import logging
import socket
import sys
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler
from typing import Any, Protocol

from deploy.daemon.config import LOOPBACK_NAMES, ServeConfig, is_loopback
from deploy.daemon.jobs import JobRunner
from deploy.daemon.logs import LogLimiter
from deploy.daemon.reception import Pending, Reception
from deploy.daemon.validate import (
    RequestError,
    bool_field,
    content_length,
    job_id,
    only,
    parse_body,
    validate_subtask,
    validate_trial,
)

log = logging.getLogger(__name__)

#: Which methods each endpoint takes (the ``Allow`` header of a 405).
ROUTES = {
    "/health": "GET, HEAD",
    "/status": "GET, HEAD",
    "/metrics": "GET, HEAD",
    "/jobs": "GET, HEAD",
    "/trial": "POST",
    "/subtask": "POST",
    "/abort": "POST",
}
ALL_METHODS = "GET, HEAD, POST"
#: What the reserved workers serve (and what is never crowded out by other requests).
RESERVED = {("GET", "/health"), ("HEAD", "/health"), ("POST", "/abort")}
#: Accepted requests of these paths are always logged (motion and aborts: an audit trail).
ALWAYS_LOGGED = ("/trial", "/subtask", "/abort")


def _route_path(path: str) -> str:
    return path.split("?", 1)[0].rstrip("/") or "/"


def allow_for(path: str) -> str:
    p = _route_path(path)
    if p.startswith("/jobs/"):
        return "GET, HEAD"
    return ROUTES.get(p, ALL_METHODS)


class Daemon(Protocol):
    """What the HTTP layer needs of the daemon (``deploy.daemon.server.Daemon`` is one); the
    server imports this module, never the other way round."""

    cfg: ServeConfig
    runner: JobRunner

    def health(self) -> dict[str, Any]: ...

    def status(self) -> dict[str, Any]: ...

    def metrics(self) -> dict[str, Any]: ...

    def count(self, status: int) -> None: ...

    def count_event(self, name: str) -> None: ...


class Handler(BaseHTTPRequestHandler):
    """Routes one whole request (read by the reception) to the daemon; every answer is JSON
    and no exception escapes."""

    daemon: Daemon  # set on the subclass made per Daemon
    server: Server
    server_version = "ivs-deploy/1"
    sys_version = ""
    protocol_version = "HTTP/1.0"  # one request per connection

    def __init__(
        self, request: Any, client_address: Any, server: Any, data: bytes, received: float
    ) -> None:
        self._data, self._received = data, received
        super().__init__(request, client_address, server)

    # --- plumbing --------------------------------------------------------------------------
    def setup(self) -> None:
        self.command, self.path, self._sent = "", "", False
        self.requestline, self.request_version = "", "HTTP/1.0"  # until a line is parsed
        super().setup()
        self.rfile.close()
        self.rfile = io.BytesIO(self._data)  # the whole request, already read

    def log_message(self, format: str, *args: Any) -> None:  # the stdlib's stderr log: off
        pass

    def send_error(self, code: int, message: str | None = None, explain: str | None = None):
        """The stdlib's parse errors, as JSON; 501 (unknown method) becomes 405 with Allow,
        505 (HTTP/2+ request line) a 400: a malformed request is the client's error."""
        if code == 501:
            method = (self.command or "?")[:20]
            self._send(
                405, {"error": f"method {method!r} not allowed"}, {"Allow": allow_for(self.path)}
            )
            return
        if code == 505:
            code, message = 400, "HTTP version not supported (use HTTP/1.0 or HTTP/1.1)"
        self._send(code, {"error": message or self.responses.get(code, ("error",))[0]})

    def _send(self, status: int, body: dict[str, Any], headers: dict[str, str] | None = None):
        if self._sent:
            return
        self._sent = True
        self.close_connection = True
        if self.request_version == "HTTP/0.9":  # always answer with a status line and headers
            self.request_version = "HTTP/1.0"
        data = (json.dumps(body, allow_nan=False, default=str) + "\n").encode()
        # Counted before the write: a client that reads /metrics right after this response must
        # see it counted (counting after the write raced with the client's next request).
        self.daemon.count(status)
        try:
            self.connection.settimeout(self.daemon.cfg.request_timeout_s)
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(data)
        except (OSError, ValueError):  # the client is gone (or its socket already closed)
            self.daemon.count_event("client_gone")
        self.server.log_request(
            self.command or "", self.path, status, self._received, self.client_address[0]
        )

    def handle_one_request(self) -> None:
        try:
            super().handle_one_request()
        except OSError:  # the client went away while we answered
            self.close_connection = True
            self.daemon.count_event("client_gone")

    def parse_request(self) -> bool:
        ok = super().parse_request()
        if not ok and not self._sent:  # a blank request line: the stdlib closes silently
            self._send(400, {"error": "empty request line"})
        return ok

    def _check_access(self) -> None:
        cfg = self.daemon.cfg
        if cfg.token:
            got = self.headers.get("Authorization", "")
            want = f"Bearer {cfg.token}"
            if not hmac.compare_digest(got.encode("utf-8", "replace"), want.encode()):
                raise RequestError(
                    401, "missing or wrong bearer token", {"WWW-Authenticate": "Bearer"}
                )
        elif is_loopback(cfg.host):
            host = (self.headers.get("Host") or "").strip()
            name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
            if host and name not in LOOPBACK_NAMES:
                shown = host if len(host) <= 60 else host[:60] + "..."
                raise RequestError(403, f"Host {shown!r} is not a loopback name")

    def _body(self) -> dict[str, Any]:
        cfg = self.daemon.cfg
        if self.headers.get("Transfer-Encoding"):
            raise RequestError(411, "send a Content-Length (chunked bodies are not accepted)")
        length = content_length(self.headers.get_all("Content-Length"), cfg.max_body_bytes)
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if length and ctype != "application/json":
            raise RequestError(415, "POST bodies must be Content-Type: application/json")
        raw = self.rfile.read(length) if length else b""
        if len(raw) < length:
            raise RequestError(400, f"body shorter than Content-Length ({len(raw)} < {length})")
        return parse_body(raw, cfg.max_json_depth)

    def _handle(self, route: Callable[[], tuple[int, dict[str, Any]]]) -> None:
        try:
            self._check_access()
            status, body = route()
            self._send(status, body)
        except RequestError as e:
            self._send(e.status, {"error": e.message}, e.headers)
        except ConnectionError:  # the client went away
            self.daemon.count_event("client_gone")
        except Exception as e:  # a bug here must not take the daemon down
            log.exception("request handler failed")
            self._send(500, {"error": f"internal error: {type(e).__name__}"})

    # --- routes ----------------------------------------------------------------------------
    def do_GET(self) -> None:  # noqa: N802
        self._handle(self._get)

    def do_HEAD(self) -> None:  # noqa: N802
        self._handle(self._get)

    def do_POST(self) -> None:  # noqa: N802
        self._handle(self._post)

    def _not_allowed(self) -> None:
        def route() -> tuple[int, dict[str, Any]]:
            raise RequestError(
                405, f"method {self.command} not allowed", {"Allow": allow_for(self.path)}
            )

        self._handle(route)

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_TRACE = do_CONNECT = _not_allowed

    def _get(self) -> tuple[int, dict[str, Any]]:
        path = _route_path(self.path)
        d = self.daemon
        if path == "/health":
            return 200, d.health()
        if path == "/status":
            return 200, d.status()
        if path == "/metrics":
            return 200, d.metrics()
        if path == "/jobs":
            return 200, {"jobs": d.runner.jobs()}
        if path.startswith("/jobs/"):
            tail = path[len("/jobs/") :]
            job = d.runner.job(job_id(tail))
            if job is None:
                raise RequestError(404, f"no job {tail!r}")
            return 200, job.to_dict()
        if path in ROUTES:
            raise RequestError(405, f"{path} takes {ROUTES[path]}", {"Allow": ROUTES[path]})
        raise RequestError(404, f"no such endpoint {path[:60]!r}")

    def _post(self) -> tuple[int, dict[str, Any]]:
        path = _route_path(self.path)
        d = self.daemon
        if ROUTES.get(path) != "POST":
            if path in ROUTES or path.startswith("/jobs/"):
                allow = allow_for(path)
                raise RequestError(405, f"{path[:60]} takes {allow}", {"Allow": allow})
            raise RequestError(404, f"no such endpoint {path[:60]!r}")
        body = self._body()
        if path == "/abort":
            only(body, set())
            return 200, d.runner.abort()
        if path == "/trial":
            kind, params = "trial", validate_trial(body, d.cfg.max_seed)
        else:
            kind, params = "subtask", validate_subtask(body)
        wait = bool_field(body, "wait")
        job = d.runner.submit(kind, params)
        if wait and job.done.wait(d.cfg.wait_timeout_s):
            return 200, job.to_dict()
        return 202, job.to_dict()


def _listen(address: tuple[str, int], backlog: int) -> socket.socket:
    """A non-blocking listening socket on ``address`` (IPv4 preferred for a name)."""
    host, port = address
    infos = socket.getaddrinfo(
        host.strip("[]") or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
    )
    family, kind, proto, _, sockaddr = next((i for i in infos if i[0] == socket.AF_INET), infos[0])
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(sockaddr)
        sock.listen(backlog)
        sock.setblocking(False)
    except BaseException:
        sock.close()
        raise
    return sock


class Server:
    """The listening socket, the reception (requests read whole, in one thread) and the
    workers (one thread per whole request, at most ``max_connections``, plus
    ``reserve_connections`` kept for /health and /abort)."""

    def __init__(self, address: tuple[str, int], handler: type[Handler], daemon: Daemon) -> None:
        cfg = daemon.cfg
        self.cfg = cfg
        self.events, self.count = daemon.count_event, daemon.count
        self.RequestHandlerClass = handler
        self.limiter = LogLimiter(cfg.log_burst, cfg.log_interval_s)
        self._workers = threading.BoundedSemaphore(cfg.max_connections)
        self._reserve = (
            threading.BoundedSemaphore(cfg.reserve_connections) if cfg.reserve_connections else None
        )
        self.socket = _listen(address, cfg.backlog)
        self.server_address = self.socket.getsockname()
        self.reception = Reception(
            self.socket, cfg, self._dispatch, self._refused, self.events, self.limiter.flush
        )
        self._done = threading.Event()
        self._done.set()

    # --- lifecycle (the names of socketserver's, which Daemon uses) -------------------------
    def serve_forever(self, poll_interval: float = 0.1) -> None:
        self._done.clear()
        try:
            self.reception.run(poll_interval)
        finally:
            self.limiter.flush(force=True)
            self._done.set()

    def shutdown(self) -> None:
        """Stop the reception loop and wait for it (requests in workers finish on their own)."""
        self.reception.stop()
        self._done.wait(5.0)

    def server_close(self) -> None:
        with contextlib.suppress(OSError):
            self.socket.close()

    # --- requests ---------------------------------------------------------------------------
    def _dispatch(self, p: Pending) -> bool:
        """A whole request: a worker thread for it, or False (none free)."""
        head = p.head
        route = (head.method, _route_path(head.path)) if head is not None else None
        sem = None
        if route in RESERVED and self._reserve is not None and self._reserve.acquire(False):
            sem = self._reserve
        elif self._workers.acquire(blocking=False):
            sem = self._workers
        if sem is None:
            return False
        t = threading.Thread(target=self._serve_one, args=(p, sem.release), daemon=True)
        try:
            t.start()
        except RuntimeError:  # cannot start a thread: answered like any overload
            sem.release()
            return False
        return True

    def _serve_one(self, p: Pending, release: Callable[[], None]) -> None:
        try:
            self.RequestHandlerClass(p.sock, p.addr, self, bytes(p.buf), p.t0)
        except Exception:
            self.handle_error(p.sock, p.addr)
        finally:
            self.shutdown_request(p.sock)
            release()

    @staticmethod
    def shutdown_request(sock: socket.socket) -> None:
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_WR)
        with contextlib.suppress(OSError):
            sock.close()

    def _refused(self, p: Pending, status: int) -> None:
        """An answer the reception sent itself (401, 408, 414, 431, 503)."""
        self.count(status)
        head = p.head
        client = p.addr[0] if isinstance(p.addr, tuple) and p.addr else "?"
        self.log_request(
            head.method if head else "", head.path if head else "", status, p.t0, client
        )

    def log_request(self, method: str, path: str, status: int, t0: float, client: str) -> None:
        """One "request" line, unless the limiter leaves it out (accepted motion requests and
        aborts are always logged)."""
        always = method == "POST" and status < 400 and _route_path(path) in ALWAYS_LOGGED
        kind = (
            "unauthenticated"
            if status in (401, 403)
            else "refused"
            if status >= 400
            else "answered"
        )
        if not always and not self.limiter.allow(kind, status):
            return
        shown = path if len(path) <= 200 else path[:200] + "..."
        log.info(
            "request",
            extra={
                "fields": {
                    "method": method[:20],
                    "path": shown,
                    "status": status,
                    "ms": round((time.monotonic() - t0) * 1e3, 2),
                    "client": client,
                }
            },
        )

    def handle_error(self, request: Any, client_address: Any) -> None:
        """An exception escaped a handler: a gone client is counted, anything else logged as
        one JSON line (never the stdlib's traceback on stderr)."""
        err = sys.exc_info()[1]
        if isinstance(err, (OSError, ValueError)):
            self.events("client_gone")
            return
        log.error("connection handler failed", exc_info=True)
