"""HTTP handling: the listening server (backlog, connection cap, request deadline) and the
request handler (routes, access checks, JSON answers).

Properties a hostile client cannot break (tests/deploy/test_daemon_fuzz.py):

- every answer is JSON, including the stdlib's own parse errors; an unsupported method gets 405
  with an ``Allow`` header; a malformed request line, header or body gets a 4xx, never a 5xx;
- the whole request (line, headers, body) must arrive within ``request_deadline_s``; a client
  that trickles bytes is answered 408 or cut off, and cannot hold a thread longer than that;
- at most ``max_connections`` requests are handled at once; beyond that ``reserve_connections``
  more answer only ``GET /health`` and ``POST /abort``; the rest wait at most ``SLOT_WAIT_S``
  for a slot and then get a quick 503;
- a client that goes away mid-request is counted (``client_gone`` in /metrics), not logged as a
  traceback.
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
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Protocol

from deploy.daemon.config import LOOPBACK_NAMES, ServeConfig, is_loopback
from deploy.daemon.jobs import JobRunner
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
#: What a connection beyond the cap (on a reserve slot) may still ask.
RESERVED = {("GET", "/health"), ("HEAD", "/health"), ("POST", "/abort")}
#: With every slot and the reserve busy, the accept loop waits this long for a slot to free
#: before answering 503 (bounds what a connection flood costs the loop per connection).
SLOT_WAIT_S = 0.02


class RequestTimeout(OSError):
    """The client did not send the whole request in time (answered 408). Not a TimeoutError,
    which the stdlib would swallow without an answer."""


class DeadlineReader(io.RawIOBase):
    """Socket reads that give up at an absolute deadline (and after ``per_read_s`` of silence)."""

    def __init__(self, sock: socket.socket, deadline: float, per_read_s: float) -> None:
        self.sock, self.deadline, self.per_read_s = sock, deadline, per_read_s

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise RequestTimeout("the request deadline passed")
        self.sock.settimeout(min(self.per_read_s, left))
        try:
            return self.sock.recv_into(buffer)
        except TimeoutError as e:
            raise RequestTimeout(f"no data for {self.sock.gettimeout():.1f} s") from e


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
    """Routes requests to the daemon; every answer is JSON and no exception escapes."""

    daemon: Daemon  # set on the subclass made per Daemon
    reserved_only = False  # set per request on a connection beyond the cap
    server_version = "ivs-deploy/1"
    sys_version = ""
    protocol_version = "HTTP/1.0"  # one request per connection: the deadline covers all of it

    # --- plumbing --------------------------------------------------------------------------
    def setup(self) -> None:
        cfg = self.daemon.cfg
        self._t0 = time.perf_counter()
        self.command, self.path, self._sent = "", "", False
        self.requestline, self.request_version = "", "HTTP/1.0"  # until a line is parsed
        super().setup()
        plain = self.rfile
        deadline = time.monotonic() + cfg.request_deadline_s
        if self.reserved_only:  # a reserve slot: a short deadline, so it frees up fast
            deadline = time.monotonic() + min(cfg.request_deadline_s, 1.0)
        reader = DeadlineReader(self.connection, deadline, cfg.request_timeout_s)
        self.rfile = io.BufferedReader(reader, 8192)
        plain.close()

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
        path = self.path if len(self.path) <= 200 else self.path[:200] + "..."
        log.info(
            "request",
            extra={
                "fields": {
                    "method": (self.command or "")[:20],
                    "path": path,
                    "status": status,
                    "ms": round((time.perf_counter() - self._t0) * 1e3, 2),
                    "client": self.client_address[0],
                }
            },
        )

    def handle_one_request(self) -> None:
        try:
            super().handle_one_request()
        except RequestTimeout as e:
            self.close_connection = True
            self.daemon.count_event("request_timeout")
            self._send(408, {"error": f"request timed out: {e}"})
        except OSError:  # the client went away while we read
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
            if self.reserved_only and (self.command, _route_path(self.path)) not in RESERVED:
                raise RequestError(
                    503, "over capacity: only /health and /abort answered", {"Retry-After": "1"}
                )
            status, body = route()
            self._send(status, body)
        except RequestError as e:
            self._send(e.status, {"error": e.message}, e.headers)
        except RequestTimeout as e:
            self.daemon.count_event("request_timeout")
            self._send(408, {"error": f"request timed out: {e}"})
        except ConnectionError:  # the client went away while we read its body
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


def _over_capacity_reply() -> bytes:
    body = (json.dumps({"error": "over capacity: too many connections"}) + "\n").encode()
    head = (
        "HTTP/1.0 503 Service Unavailable\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\nRetry-After: 1\r\nConnection: close\r\n\r\n"
    )
    return head.encode() + body


OVER_CAPACITY = _over_capacity_reply()


class Server(ThreadingHTTPServer):
    """A threading HTTP server with a deep backlog and a cap on connections in flight."""

    daemon_threads = True

    def __init__(self, address: tuple[str, int], handler: type[Handler], daemon: Daemon) -> None:
        cfg = daemon.cfg
        self.request_queue_size = cfg.backlog  # read by server_activate() (listen)
        self.events = daemon.count_event
        self.count = daemon.count
        self._slots = threading.BoundedSemaphore(cfg.max_connections)
        self._reserve = threading.BoundedSemaphore(max(1, cfg.reserve_connections))
        self._has_reserve = cfg.reserve_connections > 0
        self._reserved_handler = type(
            handler.__name__ + "Reserved", (handler,), {"reserved_only": True}
        )
        super().__init__(address, handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        if self._slots.acquire(blocking=False):
            release, handler = self._slots.release, self.RequestHandlerClass
        elif self._has_reserve and self._reserve.acquire(blocking=False):
            release, handler = self._reserve.release, self._reserved_handler
            self.events("over_capacity_reserve")
        elif self._slots.acquire(timeout=SLOT_WAIT_S):  # a burst of quick requests drains fast
            release, handler = self._slots.release, self.RequestHandlerClass
        else:
            self._refuse(request)
            return
        t = threading.Thread(
            target=self._serve_one, args=(request, client_address, handler, release), daemon=True
        )
        try:
            t.start()
        except RuntimeError:  # cannot start a thread: answer like any overload
            release()
            self._refuse(request)

    def _serve_one(self, request: Any, client_address: Any, handler: type, release) -> None:
        try:
            handler(request, client_address, self)
        except Exception:
            self.handle_error(request, client_address)
        finally:
            self.shutdown_request(request)
            release()

    def _refuse(self, request: socket.socket) -> None:
        """A quick 503 on the accept thread: nothing is read but what already arrived."""
        self.events("over_capacity")
        self.count(503)
        with contextlib.suppress(OSError):
            request.settimeout(0.05)
            request.sendall(OVER_CAPACITY)
            request.setblocking(False)
            request.recv(65536)  # drained, so the close is a FIN rather than a reset
        self.shutdown_request(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        """An exception escaped a handler: a gone client is counted, anything else logged as
        one JSON line (never the stdlib's traceback on stderr)."""
        err = sys.exc_info()[1]
        if isinstance(err, (OSError, ValueError)):
            self.events("client_gone")
            return
        log.error("connection handler failed", exc_info=True)
