"""The daemon under hostile clients: a seeded fuzz of malformed requests over raw sockets
(methods, request lines, headers, paths, job ids, JSON bombs, oversize bodies, trickling and
early disconnects), a connection burst, the connection cap and the request deadline.

The session is ``RecordingSession``: any motion call is recorded, and none may happen (but for
the one trial that holds a worker in the test of busy workers).
"""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

from deploy.daemon import Daemon, ServeConfig
from deploy.daemon.probe import (
    Probe,
    RecordingSession,
    SlowClients,
    abort_latency,
    burst_health,
    fuzz,
    http_get,
    judge,
    send_probe,
    trickle_probes,
)

SEED = int(os.environ.get("IVS_FUZZ_SEED", "20261215"))
TOKEN = "s3cret-token-0123456789"
#: The bound on a token-bearing /abort under 500 slow unauthenticated clients. Measured on the
#: 2-core CI machine: p50 about 1-2 ms, max under 20 ms (docs/DEPLOY.md, "Hostile clients").
ABORT_MAX_MS = 100.0
FAST = dict(request_deadline_s=0.5, request_timeout_s=0.25)


@pytest.fixture
def daemon():
    d = Daemon(ServeConfig(port=0, **FAST), RecordingSession()).start()
    yield d
    d.close("test end")


def test_fuzz_malformed_requests_never_5xx_never_move(daemon: Daemon, capfd) -> None:
    report = fuzz(daemon.address[1], seed=SEED, n=2400, workers=8, trickles=4)
    summary = report.summary()
    assert report.tried >= 2000
    assert report.server_errors == [], summary
    assert report.problems == [], [(o.probe.category, o.problem) for o in report.problems[:5]]
    assert daemon.session.motions == []  # type: ignore[union-attr]
    assert report.health_ms and report.health_failures == 0, summary
    assert max(report.health_ms) < 1000.0, summary
    conn = daemon.metrics()["daemon"]["connections"]
    assert conn.get("client_gone", 0) > 0  # hang-ups were counted, not printed
    assert "Traceback" not in capfd.readouterr().err


@pytest.mark.parametrize(
    "method", ["TRACE", "PUT", "DELETE", "PATCH", "OPTIONS", "CONNECT", "BREW", "get"]
)
def test_unsupported_methods_get_405_json_with_allow(daemon: Daemon, method: str) -> None:
    data = f"{method} /trial HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode()
    out = send_probe(daemon.address[1], Probe("method", data))
    assert out.status == 405 and out.problem is None
    raw = _raw(daemon, data)
    assert b"Allow: POST\r\n" in raw and b'"error"' in raw


def _raw(daemon: Daemon, data: bytes) -> bytes:
    with socket.create_connection(daemon.address, timeout=5) as s:
        s.sendall(data)
        raw = b""
        while chunk := s.recv(65536):
            raw += chunk
    return raw


@pytest.mark.parametrize(
    ("path", "status"),
    [("/jobs/" + "9" * 5000, 404), ("/jobs/\xb2\xb3", 404), ("/jobs/1234567890", 404)],
)
def test_job_ids_are_bounded_ascii_digits(daemon: Daemon, path: str, status: int) -> None:
    data = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode("latin-1")
    assert judge(Probe("path", data), _raw(daemon, data)).status == status


def test_json_bomb_is_400(daemon: Daemon) -> None:
    body = b"[" * 5000 + b"]" * 5000
    head = f"POST /trial HTTP/1.1\r\nContent-Type: application/json\r\nContent-Length: {len(body)}"
    out = judge(Probe("bomb", b""), _raw(daemon, head.encode() + b"\r\n\r\n" + body))
    assert out.status == 400 and out.problem is None


def test_trickling_client_is_cut_off_at_the_deadline(daemon: Daemon) -> None:
    t = time.monotonic()
    out = send_probe(daemon.address[1], trickle_probes(1)[0], timeout=5.0)
    assert out.problem is None and time.monotonic() - t < 2.0
    assert out.status in (408, None)
    assert daemon.metrics()["daemon"]["connections"]["request_timeout"] >= 1


def test_burst_of_200_connections_keeps_health_fast(daemon: Daemon) -> None:
    result = burst_health(daemon.address[1], connections=200, rounds=3)
    assert set(result["health_status"]) == {"200"}, result
    assert result["health_max_ms"] < 1000.0, result
    # the burst itself is answered 200, 503 (over the connection cap) or, on a loaded machine,
    # 408 (its request deadline passed): never a 5xx from a crash, never a hang
    assert set(result["burst_status"]) <= {"200", "408", "503"}, result


class BlockingSession(RecordingSession):
    """A trial that runs until released: a "wait": true request holds a worker meanwhile."""

    def __init__(self) -> None:
        super().__init__()
        self.release = threading.Event()

    def run_trial(self, *, seed: int, abort) -> dict:
        super().run_trial(seed=seed, abort=abort)
        while not (self.release.is_set() or abort.is_set()):
            time.sleep(0.01)
        return {"status": "done"}


def test_idle_connections_hold_no_worker() -> None:
    # Idle sockets must outlive the test's sleeps on a loaded machine: a long deadline.
    cfg = ServeConfig(port=0, max_connections=2, reserve_connections=1, request_deadline_s=20.0)
    d = Daemon(cfg, RecordingSession()).start()
    idle = []
    try:
        for _ in range(20):  # ten times the workers: connected, sending nothing
            idle.append(socket.create_connection(d.address, timeout=5))
        time.sleep(0.2)
        port = d.address[1]
        assert http_get(port, "/status")[0] == 200
        assert http_get(port, "/health")[0] == 200
        assert d.metrics()["daemon"]["connections"]["pending"] == 20
    finally:
        for s in idle:
            s.close()
        d.close()


def test_full_pending_list_drops_the_oldest_not_the_newest() -> None:
    cfg = ServeConfig(port=0, max_pending=8, request_deadline_s=20.0)
    d = Daemon(cfg, RecordingSession()).start()
    idle = []
    try:
        for _ in range(8):
            idle.append(socket.create_connection(d.address, timeout=5))
            time.sleep(0.01)
        time.sleep(0.2)
        t = time.monotonic()
        assert http_get(d.address[1], "/health")[0] == 200  # the newcomer is served
        assert time.monotonic() - t < 0.5
        assert idle[0].recv(4096).startswith(b"HTTP/1.0 503")  # the oldest made room
        assert d.metrics()["daemon"]["connections"]["evicted"] >= 1
    finally:
        for s in idle:
            s.close()
        d.close()


def test_busy_workers_answer_503_quickly_and_keep_health_and_abort() -> None:
    session = BlockingSession()
    cfg = ServeConfig(port=0, max_connections=1, reserve_connections=1)
    d = Daemon(cfg, session).start()
    port = d.address[1]
    waiting = threading.Thread(
        target=send_probe,
        args=(port, Probe("wait", _trial_wait())),
        kwargs={"timeout": 10.0},
        daemon=True,
    )
    try:
        waiting.start()  # holds the only worker until the trial ends
        deadline = time.monotonic() + 5.0
        while not session.motions:
            assert time.monotonic() < deadline, "the trial never started"
            time.sleep(0.01)
        t = time.monotonic()
        status, body = http_get(port, "/status")
        assert status == 503 and b"over capacity" in body
        assert time.monotonic() - t < 0.5
        assert http_get(port, "/health")[0] == 200  # on the reserve
        assert d.metrics()["daemon"]["connections"]["over_capacity"] >= 1
    finally:
        session.release.set()
        waiting.join(5.0)
        d.close()


def _trial_wait() -> bytes:
    body = b'{"seed": 1, "wait": true}'
    return (
        b"POST /trial HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        + f"Content-Length: {len(body)}\r\n\r\n".encode()
        + body
    )


def _raise_fd_limit(need: int) -> None:
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < need:
        if hard != resource.RLIM_INFINITY and hard < need:
            pytest.skip(f"needs {need} file descriptors, the hard limit is {hard}")
        resource.setrlimit(resource.RLIMIT_NOFILE, (need, hard))


def test_token_abort_is_fast_under_500_slow_unauthenticated_clients() -> None:
    _raise_fd_limit(4096)  # 500 client ends and 500 daemon ends live in this process
    session = RecordingSession()
    d = Daemon(ServeConfig(port=0, token=TOKEN), session).start()
    try:
        port = d.address[1]
        with SlowClients(port, 500, interval_s=0.25) as slow:
            time.sleep(1.0)  # every slow client has connected and sent part of its head
            assert slow.connected == 500
            result = abort_latency(port, TOKEN, n=40, pause_s=0.02)
            assert slow.connected >= 490, "the slow clients were not held during the aborts"
        assert result["status"] == {"200": 40}, result
        assert result["max_ms"] < ABORT_MAX_MS, result
        assert session.motions == []
    finally:
        d.close()


def test_the_oracle_counts_a_connection_dropped_without_a_reply() -> None:
    req = b"GET /health HTTP/1.1\r\n\r\n"
    for mode in ("send", "half"):
        assert judge(Probe("x", req, mode), b"").problem == "closed without a reply"
    assert judge(Probe("x", req, "trickle"), b"").problem is None  # cut off: the point of it
    ok = b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\r\n{}"
    assert judge(Probe("x", req), ok).problem is None
