"""A hostile client for the daemon: seeded malformed requests over raw sockets, a recording
session that counts motion calls, and a /health latency probe under a connection burst.

Used by tests/deploy/test_daemon_fuzz.py and scripts/probe_daemon.py; it needs nothing but the
standard library, so it can probe any daemon build (an older checkout included).

Every generated request is malformed on purpose (bad method, line, header, path, id or body), so
a daemon that is right answers each with a 4xx (or nothing, where the client hung up) and never
calls the session's motion methods.
"""

from __future__ import annotations

import asyncio
import json
import logging
import random
import socket
import statistics
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

POST_PATHS = ("/trial", "/subtask", "/abort")


class LogRecords(logging.Handler):
    """Keeps every record it is handed (``records``): what the daemon logged, to be counted."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


GET_PATHS = ("/health", "/status", "/metrics", "/jobs")
ODD_METHODS = (
    "TRACE",
    "PUT",
    "DELETE",
    "PATCH",
    "OPTIONS",
    "CONNECT",
    "PROPFIND",
    "MKCOL",
    "G3T",
    "get",
    "Post",
    "BREW",
    "M-SEARCH",
)


class RecordingSession:
    """A session that moves nothing and records every motion call (``motions``)."""

    def __init__(self) -> None:
        self.motions: list[tuple] = []
        self.lock = threading.Lock()

    def run_trial(self, *, seed: int, abort: Any) -> dict:
        with self.lock:
            self.motions.append(("trial", seed))
        return {"status": "done"}

    def run_subtask(self, *, kind: str, peg: Any, block: Any, abort: Any) -> dict:
        with self.lock:
            self.motions.append(("subtask", kind, peg, block))
        return {"status": "done"}

    def abort(self) -> None:
        pass

    def status(self) -> dict:
        return {"backend": "recording"}

    def metrics(self) -> dict:
        with self.lock:
            return {"motions": len(self.motions)}


@dataclass(frozen=True)
class Probe:
    """One raw request: the bytes, and how the client behaves."""

    category: str
    data: bytes
    mode: str = "send"  # send | trickle | hangup (send, close without reading) | half (SHUT_WR)


def _request(method: str, path: str, body: bytes = b"", headers: dict | None = None) -> bytes:
    h = {"Host": "127.0.0.1", "Content-Type": "application/json"}
    if body:
        h["Content-Length"] = str(len(body))
    h.update(headers or {})
    lines = [f"{method} {path} HTTP/1.1"] + [f"{k}: {v}" for k, v in h.items() if v is not None]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body


def _bad_bodies(rng: random.Random) -> list[tuple[str, bytes]]:
    deep = rng.randint(9, 20000)
    return [
        ("json_bomb_array", b"[" * deep + b"]" * deep),
        ("json_bomb_object", b'{"a":' * min(deep, 3000) + b"1" + b"}" * min(deep, 3000)),
        ("json_bomb_unclosed", b"[" * deep),
        ("not_utf8", bytes(rng.randrange(128, 256) for _ in range(rng.randint(1, 40)))),
        ("nan", b'{"seed": NaN}'),
        ("infinity", b'{"seed": -Infinity}'),
        ("huge_int", b'{"seed": ' + b"9" * rng.randint(20, 6000) + b"}"),
        ("float_id", b'{"kind": "place", "peg": 1.0}'),
        ("bool_id", b'{"kind": "pick", "block": true}'),
        ("string_seed", b'{"seed": "7"}'),
        ("duplicate", b'{"seed": 1, "seed": 2}'),
        ("unknown_field", b'{"seed": 1, "speed_mm_s": 1000}'),
        ("peg_range", b'{"kind": "place", "peg": %d}' % rng.choice([-1, 12, 30, 40, 2**40])),
        ("block_range", b'{"kind": "pick", "block": %d}' % rng.choice([-1, 6, 99])),
        ("seed_range", b'{"seed": %d}' % rng.choice([-5, 2**31, 2**63])),
        ("no_kind", b'{"peg": 3}'),
        ("kind_type", b'{"kind": ["pick"], "block": 1}'),
        ("kind_case", b'{"kind": "PICK", "block": 1}'),
        ("place_no_peg", b'{"kind": "place"}'),
        ("pick_nothing", b'{"kind": "pick"}'),
        ("wait_type", b'{"seed": 1, "wait": "yes"}' if rng.random() < 0.5 else b'{"wait": 1}'),
        ("array", b"[1, 2, 3]"),
        ("null", b"null"),
        ("scalar", b"42"),
        ("truncated", b'{"seed": 1'),
        ("garbage", bytes(rng.randrange(32, 127) for _ in range(rng.randint(1, 200)))),
        ("long_key", b'{"' + b"k" * 10000 + b'": 1}'),
        ("surrogate", b'{"kind": "\\ud800", "peg": 1}'),
        ("abort_field", b'{"now": true}'),
        ("bom", b'\xef\xbb\xbf{"seed": 1}'),
    ]


def _path_probes(rng: random.Random) -> list[tuple[str, str]]:
    digits = "".join(rng.choice("0123456789") for _ in range(rng.randint(10, 5000)))
    return [
        ("job_id_long", "/jobs/" + digits),
        ("job_id_latin1_digit", "/jobs/\xb2\xb3"),
        ("job_id_utf8_digit", "/jobs/" + "١٢٣".encode().decode("latin-1")),
        ("job_id_negative", "/jobs/-1"),
        ("job_id_hex", "/jobs/0x1f"),
        ("job_id_space", "/jobs/%201"),
        ("job_id_sub", "/jobs/1/x"),
        ("traversal", "/../../etc/passwd"),
        ("nul", "/health\x00"),
        ("absolute", "http://127.0.0.1:8765/jobs/abc"),
        ("star", "*"),
        ("percent", "/%ZZ%00"),
        ("unknown", "/" + "".join(rng.choice("abcxyz/._-~") for _ in range(rng.randint(1, 300)))),
        ("query_only", "?"),
    ]


def malformed_requests(seed: int, n: int) -> list[Probe]:
    """``n`` seeded malformed requests, drawn from every category in turn."""
    rng = random.Random(seed)
    makers = [
        _method_probe,
        _line_probe,
        _header_probe,
        _path_probe,
        _body_probe,
        _body_probe,
        _length_probe,
        _hangup_probe,
    ]
    out = [makers[i % len(makers)](rng) for i in range(n)]
    return out


def _method_probe(rng: random.Random) -> Probe:
    method = rng.choice(ODD_METHODS + ("X" * rng.randint(30, 3000),))
    path = rng.choice(POST_PATHS + GET_PATHS + ("/jobs/1", "/nope"))
    body = b'{"seed": 1}' if method in ("PUT", "PATCH") else b""
    return Probe("method", _request(method, path, body))


def _line_probe(rng: random.Random) -> Probe:
    path = rng.choice(GET_PATHS + POST_PATHS)
    line = rng.choice(
        [
            f"GET {path} HTTP/2.0",
            f"GET {path} HTTP/9.9",
            f"GET {path} HTTP/1.1 extra",
            f"GET {path} HTTP/abc",
            f"GET {path} HTTP/1.1.1",
            f"GET {path} FTP/1.0",
            "GET",
            "",
            f"GET  {path}  HTTP/1.1",
            f"GET /{'a' * rng.randint(65537, 70000)} HTTP/1.1",
            f"POST {path} HTTP/0.9",
            f"\x00\x01\x02 {path} HTTP/1.1",
        ]
    )
    return Probe("request_line", (line + "\r\nHost: 127.0.0.1\r\n\r\n").encode("latin-1"))


def _header_probe(rng: random.Random) -> Probe:
    path = rng.choice(POST_PATHS)
    head = f"POST {path} HTTP/1.1\r\n"
    choice = rng.randrange(9)
    if choice == 0:
        extra = "no colon here\r\n"
    elif choice == 1:
        extra = "".join(f"X-H{i}: {i}\r\n" for i in range(rng.randint(101, 300)))
    elif choice == 2:
        extra = f"X-Long: {'v' * rng.randint(65537, 70000)}\r\n"
    elif choice == 3:
        extra = "X-Bin: \xff\xfe\x80\r\n"
    elif choice == 4:
        extra = "Host: evil.example:8765\r\n"
    elif choice == 5:
        extra = "Transfer-Encoding: chunked\r\n"
    elif choice == 6:
        extra = "Content-Type: text/plain\r\nContent-Length: 11\r\n"
    elif choice == 7:
        extra = " folded: continuation\r\n"
    else:
        extra = "Expect: 100-continue\r\nContent-Type: application/json\r\nContent-Length: 1\r\n"
    body = b'a\r\n{"seed": 1}\r\n0\r\n\r\n' if choice == 5 else b"x" if choice == 8 else b""
    if choice == 6:
        body = b'{"seed": 1}'
    data = (head + "Host: 127.0.0.1\r\n" + extra + "\r\n").encode("latin-1") + body
    if choice == 4:  # a foreign Host on a valid-looking body: still never a motion
        data = _request("POST", "/trial", b'{"seed": 1}', {"Host": "evil.example:8765"})
    return Probe("header", data)


def _path_probe(rng: random.Random) -> Probe:
    name, path = rng.choice(_path_probes(rng))
    method = rng.choice(["GET", "HEAD", "POST"])
    body = b"[]" if method == "POST" else b""  # never a valid motion body
    return Probe("path:" + name, _request(method, path, body))


def _body_probe(rng: random.Random) -> Probe:
    name, body = rng.choice(_bad_bodies(rng))
    path = rng.choice(["/trial", "/subtask"])
    if name == "abort_field":
        path = "/abort"
    if len(body) > 16 * 1024 and rng.random() < 0.5:
        return Probe("body:oversize", _request("POST", path, body))
    mode = rng.choice(["send", "send", "send", "half"])
    return Probe("body:" + name, _request("POST", path, body), mode)


def _length_probe(rng: random.Random) -> Probe:
    value = rng.choice(
        ["abc", "-1", "+5", "1_0", " 0x10", "99999999999999999999", "1e3", "", "5, 6", "\xb3"]
    )
    headers = {"Content-Length": value}
    if rng.random() < 0.3:  # two different lengths: a smuggling attempt
        data = _request("POST", "/trial", b'{"seed": 1}')
        data = data.replace(b"\r\n\r\n", b"\r\nContent-Length: 3\r\n\r\n", 1)
        return Probe("length:conflict", data)
    if rng.random() < 0.3:  # longer than the body; the client half-closes
        return Probe(
            "length:short_body",
            _request("POST", "/trial", b'{"seed"', {"Content-Length": "500"}),
            "half",
        )
    return Probe("length:" + value.strip()[:8], _request("POST", "/trial", b"{}", headers))


def _hangup_probe(rng: random.Random) -> Probe:
    full = _request("GET", rng.choice(GET_PATHS))
    choice = rng.randrange(4)
    if choice == 0:
        return Probe("hangup:empty", b"", "hangup")
    if choice == 1:
        return Probe("hangup:partial_line", full[: rng.randint(1, 10)], "hangup")
    if choice == 2:
        return Probe("hangup:before_reply", full, "hangup")
    body = b'{"kind": "pick", "block": 1}'
    data = _request("POST", "/subtask", body)  # body cut short: never complete, never a motion
    return Probe("hangup:partial_body", data[: -rng.randint(1, len(body))], "hangup")


def trickle_probes(n: int) -> list[Probe]:
    """Clients that send a valid-looking GET one byte at a time, forever."""
    return [Probe("trickle", _request("GET", "/health"), "trickle") for _ in range(n)]


@dataclass
class Outcome:
    """What the daemon answered one probe: the status (None: no status line), and faults."""

    probe: Probe
    status: int | None
    problem: str | None = None  # a non-JSON answer, a 405 without Allow, ...


def parse_reply(raw: bytes) -> tuple[int | None, dict[str, str], bytes]:
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.split(b"\r\n")
    if not lines or not lines[0].startswith(b"HTTP/"):
        return None, {}, raw
    parts = lines[0].split(b" ", 2)
    try:
        status = int(parts[1])
    except (IndexError, ValueError):
        return None, {}, raw
    headers = {}
    for line in lines[1:]:
        k, _, v = line.partition(b":")
        headers[k.decode("latin-1").strip().lower()] = v.decode("latin-1").strip()
    return status, headers, body


def send_probe(port: int, probe: Probe, timeout: float = 5.0, trickle_s: float = 0.05) -> Outcome:
    """Send one probe over a fresh connection and judge the answer."""
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    try:
        if probe.mode == "hangup":
            if probe.data:
                s.sendall(probe.data)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
            return Outcome(probe, None)
        if probe.mode == "trickle":
            deadline = time.monotonic() + timeout
            try:
                for b in probe.data * 100:
                    s.sendall(bytes([b]))
                    time.sleep(trickle_s)
                    if time.monotonic() > deadline:
                        return Outcome(probe, None, "trickling client was never cut off")
            except OSError:
                pass  # cut off: good
        else:
            try:
                s.sendall(probe.data)
                if probe.mode == "half":
                    s.shutdown(socket.SHUT_WR)
            except OSError:
                pass  # the daemon answered early and closed (e.g. a 414 before the whole line)
        raw = b""
        try:
            while chunk := s.recv(65536):
                raw += chunk
        except OSError:
            pass
    finally:
        s.close()
    return judge(probe, raw)


def judge(probe: Probe, raw: bytes) -> Outcome:
    status, headers, body = parse_reply(raw)
    if not raw:  # a client that sent a request (or half of one) waited for an answer: none came
        cut_off = probe.mode == "trickle"  # a trickler cut off without a word is what we want
        return Outcome(probe, None, None if cut_off else "closed without a reply")
    if status is None:  # an HTTP/0.9-style answer is the body alone; it must still be JSON
        headers = {"content-type": "application/json"}
        body = raw
    problem = None
    if probe.data.startswith(b"HEAD ") and status is not None and not body:
        return Outcome(probe, status)  # HEAD: headers only
    try:
        payload = json.loads(body)
        if "error" not in payload and status is not None and status >= 400:
            problem = "error answer without an 'error' field"
    except ValueError:
        problem = f"non-JSON answer: {raw[:80]!r}"
    if headers.get("content-type") != "application/json":
        problem = problem or f"content-type {headers.get('content-type')!r}"
    if status == 405 and "allow" not in headers:
        problem = "405 without an Allow header"
    return Outcome(probe, status, problem)


@dataclass
class FuzzReport:
    """Totals of a fuzz run."""

    tried: int = 0
    statuses: Counter = field(default_factory=Counter)
    server_errors: list[Outcome] = field(default_factory=list)
    problems: list[Outcome] = field(default_factory=list)
    health_ms: list[float] = field(default_factory=list)
    health_failures: int = 0

    def summary(self) -> dict[str, Any]:
        return {
            "requests_tried": self.tried,
            "status_counts": {str(k): v for k, v in sorted(self.statuses.items(), key=str)},
            "5xx": len(self.server_errors),
            "5xx_categories": dict(Counter(o.probe.category for o in self.server_errors)),
            "non_json_or_bad_answers": len(self.problems),
            "health_checks": len(self.health_ms),
            "health_failures": self.health_failures,
            "health_max_ms": round(max(self.health_ms), 1) if self.health_ms else None,
        }


def fuzz(port: int, seed: int, n: int, workers: int = 8, trickles: int = 4) -> FuzzReport:
    """Send ``n`` malformed requests (plus ``trickles`` trickling clients) from ``workers``
    threads while a watcher polls /health every 50 ms."""
    probes = malformed_requests(seed, n) + trickle_probes(trickles)
    report = FuzzReport()
    lock = threading.Lock()
    stop = threading.Event()
    it = iter(probes)

    def work() -> None:
        while True:
            with lock:
                probe = next(it, None)
            if probe is None:
                return
            try:
                out = send_probe(port, probe)
            except OSError as e:
                out = Outcome(probe, None, f"connection failed: {e}")
            with lock:
                report.tried += 1
                report.statuses[out.status] += 1
                if out.status is not None and out.status >= 500:
                    report.server_errors.append(out)
                if out.problem:
                    report.problems.append(out)

    def watch() -> None:
        while not stop.is_set():
            t = time.perf_counter()
            status, _ = http_get(port, "/health")
            with lock:
                report.health_ms.append((time.perf_counter() - t) * 1e3)
                report.health_failures += status != 200
            stop.wait(0.05)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    threads = [threading.Thread(target=work, daemon=True) for _ in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    watcher.join()
    return report


def http_get(port: int, path: str, timeout: float = 5.0) -> tuple[int | None, bytes]:
    """A plain GET; (status or None on failure, body)."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
            s.sendall(f"GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n".encode())
            raw = b""
            while chunk := s.recv(65536):
                raw += chunk
    except OSError:
        return None, b""
    status, _, body = parse_reply(raw)
    return status, body


async def _fetch(port: int, path: str, timeout: float = 30.0) -> int | None:
    """One GET on a fresh connection; None if it failed or took longer than ``timeout``."""

    async def go() -> int | None:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(f"GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n".encode())
        await writer.drain()
        raw = await reader.read()
        writer.close()
        return parse_reply(raw)[0]

    try:
        return await asyncio.wait_for(go(), timeout)
    except (TimeoutError, OSError):
        return None


async def _burst_round(port: int, connections: int, offsets: tuple[float, ...]):
    async def timed_health(delay: float) -> tuple[float, int | None]:
        await asyncio.sleep(delay)
        t = time.perf_counter()
        status = await _fetch(port, "/health")
        return (time.perf_counter() - t) * 1e3, status

    burst = [_fetch(port, "/status") for _ in range(connections)]
    probes = [timed_health(d) for d in offsets]
    results = await asyncio.gather(*burst, *probes)
    return results[:connections], results[connections:]


def burst_health(
    port: int,
    connections: int = 200,
    rounds: int = 20,
    offsets: tuple[float, ...] = (0.0, 0.002, 0.005, 0.01, 0.02),
) -> dict[str, Any]:
    """/health latency while ``connections`` clients connect at once, ``rounds`` times."""
    latencies: list[float] = []
    health_status: Counter = Counter()
    burst_status: Counter = Counter()
    for _ in range(rounds):
        burst, probes = asyncio.run(_burst_round(port, connections, offsets))
        burst_status.update(str(s) for s in burst)
        for ms, status in probes:
            latencies.append(ms)
            health_status[str(status)] += 1
    latencies.sort()
    return {
        "connections": connections,
        "rounds": rounds,
        "health_samples": len(latencies),
        "health_p50_ms": round(statistics.median(latencies), 1),
        "health_p99_ms": round(latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))], 1),
        "health_max_ms": round(latencies[-1], 1),
        "health_status": dict(health_status),
        "burst_status": dict(burst_status),
    }


class SlowClients:
    """``n`` clients that each hold a connection and trickle a request head one byte every
    ``interval_s``, never finishing it (a slowloris); a client cut off by the daemon connects
    again, so ``n`` stay connected. Use as a context manager; the trickle runs in a thread.

    ``head`` defaults to a GET without a token: on a daemon with a token these are the
    unauthenticated clients of docs/DEPLOY.md, "Hostile clients"."""

    def __init__(
        self,
        port: int,
        n: int,
        interval_s: float = 0.25,
        head: bytes = b"GET /status HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ",
    ) -> None:
        self.port, self.n, self.interval_s, self.head = port, n, interval_s, head
        self.socks: list[socket.socket | None] = []
        self.reconnects = 0
        self.connect_failures = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _connect(self) -> socket.socket | None:
        try:
            s = socket.create_connection(("127.0.0.1", self.port), timeout=2.0)
            s.sendall(self.head)
            s.setblocking(False)
            return s
        except OSError:
            self.connect_failures += 1
            return None

    def __enter__(self) -> SlowClients:
        self.socks = [self._connect() for _ in range(self.n)]
        self._thread = threading.Thread(target=self._trickle, name="slow-clients", daemon=True)
        self._thread.start()
        return self

    def _trickle(self) -> None:
        while not self._stop.wait(self.interval_s):
            for i, s in enumerate(self.socks):
                if self._stop.is_set():
                    return
                try:
                    if s is None:
                        raise OSError("not connected")
                    s.send(b"a")
                except BlockingIOError:
                    pass  # the daemon is not reading: still connected
                except OSError:
                    if s is not None:
                        s.close()
                        self.reconnects += 1
                    self.socks[i] = self._connect()

    @property
    def connected(self) -> int:
        return sum(s is not None for s in self.socks)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for s in self.socks:
            if s is not None:
                s.close()


def timed_request(port: int, data: bytes, timeout: float = 5.0) -> tuple[int | None, float]:
    """Send one raw request on a fresh connection: (status or None, milliseconds from connect
    to the whole answer)."""
    t = time.perf_counter()
    raw = b""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
            s.sendall(data)
            while chunk := s.recv(65536):
                raw += chunk
    except OSError:
        return None, (time.perf_counter() - t) * 1e3
    return parse_reply(raw)[0], (time.perf_counter() - t) * 1e3


def abort_request(token: str | None) -> bytes:
    """A valid ``POST /abort`` (with the bearer token when one is given)."""
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return _request("POST", "/abort", b"{}", headers)


def abort_latency(port: int, token: str | None, n: int = 20, pause_s: float = 0.05) -> dict:
    """``n`` token-bearing ``POST /abort`` one after another: statuses and latency (ms)."""
    ms: list[float] = []
    statuses: Counter = Counter()
    for _ in range(n):
        status, took = timed_request(port, abort_request(token))
        statuses[str(status)] += 1
        ms.append(took)
        time.sleep(pause_s)
    ms.sort()
    return {
        "aborts": n,
        "status": dict(statuses),
        "p50_ms": round(statistics.median(ms), 1),
        "max_ms": round(ms[-1], 1),
    }


def flood(port: int, data: bytes, n: int, workers: int = 8) -> Counter:
    """Send ``data`` ``n`` times from ``workers`` threads; the status counts."""
    out: Counter = Counter()
    lock = threading.Lock()
    left = iter(range(n))

    def work() -> None:
        while True:
            with lock:
                if next(left, None) is None:
                    return
            status, _ = timed_request(port, data)
            with lock:
                out[str(status)] += 1

    threads = [threading.Thread(target=work, daemon=True) for _ in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


#: Hostile edits of an exported model's ``ivs`` metadata: (name, edit, the field the refusal
#: must name). ``edit`` maps a metadata dict to the edited one. Every one must be refused.
def _set(key: str, value: Any):
    def edit(d: dict) -> dict:
        return {**d, key: value}

    return edit


def _set_input(key: str, value: Any):
    def edit(d: dict) -> dict:
        return {**d, "input": {**d["input"], key: value}}

    return edit


def _drop(key: str):
    def edit(d: dict) -> dict:
        return {k: v for k, v in d.items() if k != key}

    return edit


MODEL_EDITS: list[tuple[str, Any, str]] = [
    ("subtasks_swapped", _set("subtasks", ["place", "pick"]), "subtasks"),
    ("subtasks_extra", _set("subtasks", ["pick", "place", "push"]), "subtasks"),
    ("subtasks_one", _set("subtasks", ["pick"]), "subtasks"),
    ("subtasks_not_list", _set("subtasks", "pick,place"), "subtasks"),
    ("rate_1000", _set("rate_hz", 1000), "rate_hz"),
    ("rate_31", _set("rate_hz", 31.0), "rate_hz"),
    ("rate_zero", _set("rate_hz", 0), "rate_hz"),
    ("rate_string", _set("rate_hz", "10"), "rate_hz"),
    ("rate_bool", _set("rate_hz", True), "rate_hz"),
    ("lambda_10", _set("lambda_mm", 10), "lambda_mm"),
    ("lambda_2_5", _set("lambda_mm", 2.5), "lambda_mm"),
    ("lambda_negative", _set("lambda_mm", -1.0), "lambda_mm"),
    ("lambda_missing", _drop("lambda_mm"), "lambda_mm"),
    ("lambda_null", _set("lambda_mm", None), "lambda_mm"),
    ("omega_2", _set("omega", 2.0), "omega"),
    ("omega_string", _set("omega", "0.7"), "omega"),
    ("kappa_zero", _set("kappa", 0), "kappa"),
    ("kappa_over_members", _set("kappa", 5), "kappa"),
    ("kappa_float", _set("kappa", 3.0), "kappa"),
    ("members_bool", _set("members", True), "members"),
    ("members_huge", _set("members", 10**6), "members"),
    ("nu_negative", _set("nu_mm", -1.0), "nu_mm"),
    ("nu_string", _set("nu_mm", "2"), "nu_mm"),
    ("format_other", _set("format", "onnx-zoo"), "format"),
    ("format_version_2", _set("format_version", 2), "format_version"),
    ("format_version_bool", _set("format_version", True), "format_version"),
    ("input_not_object", _set("input", [150, 150, 3]), "input"),
    ("input_height_string", _set_input("height", "150"), "input.height"),
    ("input_height_huge", _set_input("height", 100000), "input.height"),
    ("input_channels_4", _set_input("channels", 4), "input.channels"),
    ("input_dtype_float", _set_input("dtype", "float32"), "input.dtype"),
    ("input_name_other", _set_input("name", "pixels"), "input.name"),
    ("input_width_missing", lambda d: {**d, "input": _drop("width")(d["input"])}, "input.width"),
    ("preprocess_string", _set("preprocess", "crop 150"), "preprocess"),
    ("train_list", _set("train", []), "train"),
    ("fingerprint_number", _set("data_fingerprint", 12345), "data_fingerprint"),
    ("git_rev_list", _set("git_rev", ["abc"]), "git_rev"),
    ("created_number", _set("created", 2026), "created"),
]
