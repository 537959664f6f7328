"""The daemon under hostile clients: a seeded fuzz of malformed requests over raw sockets
(methods, request lines, headers, paths, job ids, JSON bombs, oversize bodies, trickling and
early disconnects), a connection burst, the connection cap and the request deadline.

The session is ``RecordingSession``: any motion call is recorded, and none may happen.
"""

from __future__ import annotations

import os
import socket
import time

import pytest

from deploy.daemon import Daemon, ServeConfig
from deploy.daemon.probe import (
    Probe,
    RecordingSession,
    burst_health,
    fuzz,
    http_get,
    judge,
    send_probe,
    trickle_probes,
)

SEED = int(os.environ.get("IVS_FUZZ_SEED", "20261215"))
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


def test_connection_cap_answers_503_quickly_and_reserves_health() -> None:
    # The idle sockets must outlive the test's sleeps on a loaded machine: a long deadline.
    cfg = ServeConfig(port=0, max_connections=3, reserve_connections=1, request_deadline_s=20.0)
    d = Daemon(cfg, RecordingSession()).start()
    idle = []
    try:
        for _ in range(3):  # hold every slot: connected, sending nothing
            idle.append(socket.create_connection(d.address, timeout=5))
        time.sleep(0.2)
        port = d.address[1]
        assert http_get(port, "/health")[0] == 200  # on the reserve
        status, body = http_get(port, "/status")
        assert status == 503 and b"over capacity" in body
        # The reserve slot comes back when the /status handler thread has closed its socket,
        # just after the client has its answer: wait for it before the next connection.
        before = d.metrics()["daemon"]["connections"].get("over_capacity_reserve", 0)
        time.sleep(0.5)
        idle.append(socket.create_connection(d.address, timeout=5))  # takes the reserve
        deadline = time.monotonic() + 5.0
        while d.metrics()["daemon"]["connections"].get("over_capacity_reserve", 0) <= before:
            assert time.monotonic() < deadline, "the idle connection never took the reserve"
            time.sleep(0.01)
        t = time.monotonic()
        status, body = http_get(port, "/health")
        assert status == 503 and b"too many connections" in body
        assert time.monotonic() - t < 0.5
        assert d.metrics()["daemon"]["connections"]["over_capacity"] >= 1
    finally:
        for s in idle:
            s.close()
        d.close()
    assert d.session.motions == []  # type: ignore[union-attr]
