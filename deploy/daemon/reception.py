"""The reception: one selector thread that reads every request whole before it gets a worker.

Why (docs/DEPLOY.md, "Hostile clients"): a worker per connection lets clients that connect and
then trickle their bytes hold every worker, so a token-bearing ``/abort`` waits behind them. Here
a connection whose request is still arriving costs a file descriptor and a buffer, no thread:

- the listening socket and every pending connection are non-blocking, watched by one selector;
- a request is *whole* when its head (request line and headers, at most ``max_head_bytes``) and
  its ``Content-Length`` body (at most ``max_body_bytes``) have arrived; only then is it handed
  to ``dispatch`` (a worker thread), with every byte already read;
- with a token configured, the head's ``Authorization`` is checked the moment the head is
  complete: a wrong or missing token is answered 401 from here, before any body is read and
  without a worker (the handler checks it again, with the stdlib's parse);
- the whole request must arrive within ``request_deadline_s``, with no silence longer than
  ``request_timeout_s``: else 408 and the connection is closed;
- at most ``max_pending`` connections wait here; a new one beyond that drops the one that has
  waited longest (``evicted`` in /metrics), so a flood of idle connections cannot keep a new
  ``/abort`` out: it only ever pushes out the oldest.

The quick answers sent from here (401, 408, 414, 431, 503) are small JSON bodies written with
one non-blocking send; a client that does not read them loses them.
"""

from __future__ import annotations

import contextlib
import errno
import hmac
import json
import selectors
import socket
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import Any

from deploy.daemon.config import ServeConfig

#: How often pending connections are checked against their deadlines.
SWEEP_S = 0.05
#: Connections accepted per wake-up of the selector (a burst is taken in slices).
ACCEPT_SLICE = 64


@dataclass
class Head:
    """What the reception reads from a request head (the handler parses it again, fully)."""

    method: str
    path: str
    content_length: int | None  # a single well-formed value, else None (the handler answers)
    authorization: bytes | None  # the first Authorization header's value


@dataclass
class Pending:
    """A connection whose request is still arriving."""

    sock: socket.socket
    fd: int  # the socket's descriptor (kept: a closed socket's fileno() is -1)
    addr: Any
    t0: float  # accepted (monotonic)
    last: float  # last bytes received (monotonic)
    buf: bytearray = field(default_factory=bytearray)
    scanned: int = 0  # bytes of ``buf`` already searched for line ends
    line_start: int = 0  # where the line being received starts
    lines: int = 0  # complete lines of the head so far
    head_end: int | None = None  # offset just past the blank line ending the head
    head: Head | None = None
    need: int = 0  # bytes the whole request has (head + body), once the head is known


def scan_head(p: Pending) -> int | None:
    """Advance over the newly received bytes; the head's end (just past its blank line) once
    it has arrived, else None. Lines end at LF (a CR before it is stripped), as the stdlib
    reads them: a blank first line is a request of its own (answered 400 by the handler)."""
    buf = p.buf
    while True:
        j = buf.find(b"\n", max(p.scanned, p.line_start))
        if j < 0:
            p.scanned = len(buf)
            return None
        line = bytes(buf[p.line_start : j])
        p.line_start = p.scanned = j + 1
        p.lines += 1
        if p.lines == 1:
            if not line.strip():
                return j + 1
            continue
        if line in (b"", b"\r"):
            return j + 1


def parse_head(raw: bytes, max_body_bytes: int) -> Head:
    """The request line's method and path, the body length and the Authorization value."""
    lines = raw.split(b"\n")
    words = lines[0].strip().split()
    method = words[0].decode("latin-1")[:20] if words else ""
    path = words[1].decode("latin-1") if len(words) > 1 else ""
    lengths: list[bytes] = []
    auth: bytes | None = None
    chunked = False
    for line in lines[1:]:
        name, sep, value = line.partition(b":")
        if not sep:
            continue
        key = name.strip().lower()
        if key == b"content-length":
            lengths.append(value.strip())
        elif key == b"transfer-encoding":
            chunked = True
        elif key == b"authorization" and auth is None:
            auth = value.strip()
    length = None
    if not chunked and len(set(lengths)) == 1:
        text = lengths[0]
        if text.isdigit() and len(text) <= 12 and int(text) <= max_body_bytes:
            length = int(text)
    return Head(method, path, 0 if not lengths and not chunked else length, auth)


def quick_reply(status: int, message: str, headers: dict[str, str] | None = None) -> bytes:
    """A whole HTTP/1.0 answer with a JSON ``{"error": message}`` body."""
    body = (json.dumps({"error": message}) + "\n").encode()
    lines = [
        f"HTTP/1.0 {status} {HTTPStatus(status).phrase}",
        "Server: ivs-deploy/1",
        "Content-Type: application/json",
        f"Content-Length: {len(body)}",
        "Cache-Control: no-store",
        "Connection: close",
    ] + [f"{k}: {v}" for k, v in (headers or {}).items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body


class Reception:
    """The selector loop. ``dispatch(pending)`` takes a whole request (and the socket) or
    returns False (no worker free: answered 503 here); ``refused(pending, status)`` is told of
    every answer sent from here (for counting and the log); ``event(name)`` counts connection
    events; ``tick()`` runs a few times a second."""

    def __init__(
        self,
        listener: socket.socket,
        cfg: ServeConfig,
        dispatch: Callable[[Pending], bool],
        refused: Callable[[Pending, int], None],
        event: Callable[[str], None],
        tick: Callable[[], None],
    ) -> None:
        self.listener, self.cfg = listener, cfg
        self.dispatch, self.refused, self.event, self.tick = dispatch, refused, event, tick
        self._want = f"Bearer {cfg.token}".encode() if cfg.token else None
        self._sel = selectors.DefaultSelector()
        self._pending: OrderedDict[int, Pending] = OrderedDict()  # oldest first
        self._stop = False
        self._next_sweep = 0.0

    @property
    def pending(self) -> int:
        return len(self._pending)

    def stop(self) -> None:
        self._stop = True

    def run(self, poll_interval: float = 0.1) -> None:
        """Serve until ``stop()`` (also when it came first); every pending connection is
        closed on the way out."""
        self._sel.register(self.listener, selectors.EVENT_READ, None)
        try:
            while not self._stop:
                events = self._sel.select(min(poll_interval, SWEEP_S))
                # Silence is judged as of this look: whatever had arrived by now is in
                # ``events``, however long handling them takes (a burst of hand-overs).
                looked = time.monotonic()
                for key, _ in events:
                    if key.data is None:
                        self._accept()
                    else:
                        self._read(key.data)
                if looked >= self._next_sweep:
                    self._sweep(looked)
                    self._next_sweep = looked + SWEEP_S
                    self.tick()
        finally:
            for p in list(self._pending.values()):
                self._close(p)
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(self.listener)
            self._sel.close()
            self._sel = selectors.DefaultSelector()

    # --- connections -----------------------------------------------------------------------
    def _accept(self) -> None:
        for _ in range(ACCEPT_SLICE):
            try:
                sock, addr = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # out of descriptors: make room by dropping the oldest
                self.event("accept_failed")
                if e.errno in (errno.EMFILE, errno.ENFILE) and self._pending:
                    self._evict()
                else:
                    time.sleep(0.01)
                return
            if len(self._pending) >= self.cfg.max_pending:
                self._evict()
            sock.setblocking(False)
            now = time.monotonic()
            p = Pending(sock, sock.fileno(), addr, now, now)
            self._pending[p.fd] = p
            self._sel.register(sock, selectors.EVENT_READ, p)

    def _evict(self) -> None:
        _, oldest = next(iter(self._pending.items()))
        self.event("evicted")
        self._answer(oldest, 503, "over capacity: dropped for a newer connection")

    def _release(self, p: Pending) -> None:
        self._pending.pop(p.fd, None)
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._sel.unregister(p.sock)

    def _close(self, p: Pending) -> None:
        self._release(p)
        with contextlib.suppress(OSError):
            p.sock.close()

    def _read(self, p: Pending) -> None:
        try:
            chunk = p.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self.event("client_gone")
            self._close(p)
            return
        if not chunk:  # the client closed (or half-closed) its side
            if p.head is not None:
                self._hand_over(p)  # a short body: the handler answers it
            else:
                self.event("client_gone")
                self._close(p)
            return
        p.buf += chunk
        p.last = time.monotonic()
        if p.head is None:
            end = scan_head(p)
            if end is None:
                if len(p.buf) > self.cfg.max_head_bytes:
                    self._too_large(p)
                return
            if end > self.cfg.max_head_bytes:
                self._too_large(p)
                return
            p.head_end = end
            p.head = parse_head(bytes(p.buf[:end]), self.cfg.max_body_bytes)
            if self._want is not None and not self._authorized(p.head):
                self.event("unauthenticated")
                self._answer(
                    p, 401, "missing or wrong bearer token", {"WWW-Authenticate": "Bearer"}
                )
                return
            p.need = end + (p.head.content_length or 0)
        if len(p.buf) >= p.need:
            self._hand_over(p)

    def _authorized(self, head: Head) -> bool:
        got = head.authorization or b""
        return hmac.compare_digest(got, self._want or b"")

    def _too_large(self, p: Pending) -> None:
        first_line = p.buf.find(b"\n")
        if first_line < 0 or first_line > self.cfg.max_head_bytes:
            self._answer(p, 414, f"request line over {self.cfg.max_head_bytes} bytes")
        else:
            self._answer(p, 431, f"request head over {self.cfg.max_head_bytes} bytes")

    def _hand_over(self, p: Pending) -> None:
        self._release(p)
        try:
            p.sock.setblocking(True)
        except OSError:
            self.event("client_gone")
            self._close(p)
            return
        if not self.dispatch(p):
            self.event("over_capacity")
            self._answer(p, 503, "over capacity: too many requests at once", {"Retry-After": "1"})

    def _sweep(self, now: float) -> None:
        cfg = self.cfg
        for p in list(self._pending.values()):
            if p.t0 > now:  # accepted after the look: not yet looked at
                continue
            if now - p.t0 > cfg.request_deadline_s:
                why = f"the whole request must arrive within {cfg.request_deadline_s:g} s"
            elif now - p.last > cfg.request_timeout_s:
                why = f"no data for {cfg.request_timeout_s:g} s"
            else:
                continue
            self.event("request_timeout")
            self._answer(p, 408, f"request timed out: {why}")

    def _answer(
        self, p: Pending, status: int, message: str, headers: dict[str, str] | None = None
    ) -> None:
        """A quick answer from the reception, then the connection is closed."""
        self._release(p)
        self.refused(p, status)
        with contextlib.suppress(OSError):
            p.sock.setblocking(False)
            p.sock.send(quick_reply(status, message, headers))
            p.sock.shutdown(socket.SHUT_WR)
            p.sock.recv(65536)  # what already arrived, so the close is a FIN rather than a reset
        with contextlib.suppress(OSError):
            p.sock.close()
