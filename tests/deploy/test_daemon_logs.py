"""The daemon's logs stay bounded under a flood: refused requests are logged at a bounded rate
(the first few per interval, then one summary line with the count) and a log file rotates at a
documented size and count (docs/DEPLOY.md, "Logs")."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import pytest

from deploy.daemon import Daemon, ServeConfig, configure_logging
from deploy.daemon.probe import LogRecords, RecordingSession, _request, flood, timed_request

TOKEN = "s3cret-token-0123456789"


@pytest.fixture
def records():
    handler = LogRecords()
    logger = logging.getLogger("deploy.daemon")
    old = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    yield handler.records
    logger.removeHandler(handler)
    logger.setLevel(old)


def _fields(rec: logging.LogRecord) -> dict:
    return getattr(rec, "fields", {}) or {}


def test_a_401_flood_is_logged_at_a_bounded_rate(records) -> None:
    cfg = ServeConfig(port=0, token=TOKEN, log_burst=10, log_interval_s=0.5)
    d = Daemon(cfg, RecordingSession()).start()
    try:
        port = d.address[1]
        counts = flood(port, _request("GET", "/status"), n=600, workers=8)
        assert counts == {"401": 600}
        good = _request("GET", "/health", headers={"Authorization": f"Bearer {TOKEN}"})
        time.sleep(0.7)  # the interval ends: its summary line is written
        assert timed_request(port, good)[0] == 200
        time.sleep(0.7)
        assert d.metrics()["daemon"]["responses"]["401"] == 600  # every refusal is counted
    finally:
        d.close()
    lines = [r for r in records if r.getMessage() == "request" and _fields(r)["status"] == 401]
    summaries = [r for r in records if r.getMessage() == "requests not logged"]
    assert len(lines) <= 10 * 4, len(lines)  # the burst of each interval the flood spans
    assert summaries, "no summary line for the refusals left out"
    left_out = sum(_fields(r)["count"] for r in summaries)
    assert len(lines) + left_out == 600  # the summaries account for every refusal
    assert all(set(_fields(r)["by_status"]) == {"401"} for r in summaries)
    assert any(r.getMessage() == "request" and _fields(r)["status"] == 200 for r in records)


def test_motion_and_abort_requests_are_always_logged(records) -> None:
    cfg = ServeConfig(port=0, log_burst=1, log_interval_s=60.0)
    d = Daemon(cfg, RecordingSession()).start()
    try:
        port = d.address[1]
        flood(port, _request("GET", "/nope"), n=50, workers=4)  # spends the burst
        for _ in range(3):
            assert timed_request(port, _request("POST", "/abort", b"{}"))[0] == 200
    finally:
        d.close()
    aborts = [r for r in records if r.getMessage() == "request" and _fields(r)["path"] == "/abort"]
    assert len(aborts) == 3


@pytest.fixture
def root_logging():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        root.removeHandler(h)
        h.close()
    for h in handlers:
        root.addHandler(h)
    root.setLevel(level)


def test_the_log_file_rotates_at_its_size_and_count(tmp_path: Path, root_logging) -> None:
    path = tmp_path / "deploy.jsonl"
    configure_logging(ServeConfig(log_file=str(path), log_max_bytes=20_000, log_backups=2))
    log = logging.getLogger("deploy.daemon.test")
    for i in range(3000):
        log.info("line", extra={"fields": {"i": i, "pad": "x" * 40}})
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["deploy.jsonl", "deploy.jsonl.1", "deploy.jsonl.2"], files
    assert all((tmp_path / f).stat().st_size <= 20_000 for f in files)
    last = json.loads(path.read_text().strip().splitlines()[-1])
    assert last["i"] == 2999  # the newest lines are in the live file


@pytest.mark.parametrize(("field", "value"), [("log_max_bytes", 1000), ("log_backups", -1)])
def test_log_limits_are_checked(field: str, value: int) -> None:
    with pytest.raises(ValueError, match=field):
        ServeConfig(**{field: value})
