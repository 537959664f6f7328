"""The job journal: a daemon killed mid-job (SIGKILL, power loss) is restarted, reports that job
as ``interrupted`` in /jobs, and continues the job ids (docs/DEPLOY.md, "Journal")."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from test_daemon import FakeSession, request

from deploy.daemon import Daemon, DaemonConfigError, ServeConfig
from deploy.daemon.journal import JOURNAL_NAME

CHILD = """
import sys
sys.path.insert(0, {tests!r})
from test_daemon import FakeSession
from deploy.daemon import ServeConfig, serve
sys.exit(serve(ServeConfig(port=0, state_dir={state!r}), FakeSession(time_limit_s=60.0)))
"""


def _start(script: Path) -> tuple[subprocess.Popen, object]:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen(
        [sys.executable, str(script)], stderr=subprocess.PIPE, text=True, env=env
    )
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        rec = json.loads(line)
        if rec["msg"] == "listening":
            threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep it drained
            return proc, type(
                "D", (), {"address": ("127.0.0.1", rec["port"]), "cfg": ServeConfig()}
            )()
    proc.kill()
    raise AssertionError("the daemon did not start")


def test_a_killed_job_is_reported_interrupted_and_ids_continue(tmp_path: Path) -> None:
    state = tmp_path / "state"
    script = tmp_path / "serve.py"
    script.write_text(
        textwrap.dedent(CHILD.format(tests=str(Path(__file__).parent), state=str(state)))
    )
    proc, d = _start(script)
    try:
        assert request(d, "POST", "/trial", {"seed": 4, "wait": True})[1]["id"] == 1
        status, job = request(d, "POST", "/subtask", {"kind": "place", "peg": 7})
        assert status == 202 and job["id"] == 2 and job["state"] == "running"
        proc.send_signal(signal.SIGKILL)  # no shutdown, no "job end"
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    proc, d = _start(script)
    try:
        jobs = {j["id"]: j for j in request(d, "GET", "/jobs")[1]["jobs"]}
        assert jobs[1]["state"] == "done" and jobs[1]["kind"] == "trial"
        assert jobs[2]["state"] == "interrupted" and jobs[2]["params"]["peg"] == 7
        assert "restarted" in jobs[2]["error"]
        assert request(d, "GET", "/jobs/2")[1]["state"] == "interrupted"
        status, job = request(d, "POST", "/trial", {"seed": 5, "wait": True})
        assert status == 200 and job["id"] == 3  # the ids continue
        assert request(d, "GET", "/metrics")[1]["daemon"]["jobs"]["interrupted"] == 1
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15)
    lines = [json.loads(x) for x in (state / JOURNAL_NAME).read_text().splitlines()]
    assert {x["event"] for x in lines} <= {"start", "end"}
    assert [x["job"] for x in lines if x["event"] == "start"] == [1, 2, 3]


def test_every_journal_line_is_fsynced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import deploy.daemon.journal as journal

    synced = []
    real = os.fsync
    monkeypatch.setattr(journal.os, "fsync", lambda fd: synced.append(fd) or real(fd))
    d = Daemon(ServeConfig(port=0, state_dir=str(tmp_path)), FakeSession())
    try:
        job = d.submit("trial", {"seed": 1})
        assert job.done.wait(5.0)
        time.sleep(0.1)
    finally:
        d.close()
    lines = (tmp_path / JOURNAL_NAME).read_text().splitlines()
    assert [json.loads(x)["event"] for x in lines] == ["start", "end"]
    assert len(synced) >= 2


def test_a_torn_last_line_is_skipped_and_a_second_daemon_is_refused(tmp_path: Path) -> None:
    (tmp_path / JOURNAL_NAME).write_text(
        json.dumps({"v": 1, "event": "start", "job": 7, "kind": "trial", "params": {"seed": 1}})
        + '\n{"v": 1, "event": "end", "jo'
    )
    d = Daemon(ServeConfig(port=0, state_dir=str(tmp_path)), FakeSession())
    try:
        assert d.runner.job(7).state == "interrupted"
        with pytest.raises(DaemonConfigError, match="another daemon"):
            Daemon(ServeConfig(port=0, state_dir=str(tmp_path)), FakeSession())
        assert d.submit("trial", {"seed": 2}).id == 8
    finally:
        d.close()
