"""A camera read or a policy query that never returns cannot hang the daemon: ``/abort`` and
SIGTERM hold the arm at once (the hold is commanded from the request thread, not by the stuck
job), the job is marked as given up, and the daemon says so (503 for motion) until the worker
comes back, instead of answering 409 forever."""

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
from test_daemon import request, wait_for
from test_session import _model
from test_session_jaws import spied_session

from deploy.daemon import Daemon, ServeConfig

GRACE_S = 0.3  # ServeConfig.abort_grace_s in these tests


class Blocking:
    """Wraps a call of the session (its perception, its camera read, its policy query); while
    ``armed``, a call blocks until ``release`` is set."""

    def __init__(self, fn) -> None:
        self._fn = fn
        self.armed = False
        self.entered = threading.Event()
        self.release = threading.Event()

    def __call__(self, *args, **kwargs):
        if self.armed:
            self.entered.set()
            self.release.wait()
        return self._fn(*args, **kwargs)


class TimedRobot:
    """Wraps the backend's robot: the wall time of every motion command and every hold that
    reaches it."""

    def __init__(self, robot) -> None:
        self._robot = robot
        self.moves: list[float] = []
        self.holds: list[float] = []

    def __getattr__(self, name):
        return getattr(self._robot, name)

    def _moved(self) -> None:
        self.moves.append(time.monotonic())

    def move_to(self, pose, speed=None):
        self._moved()
        return self._robot.move_to(pose, speed)

    def set_jaw(self, open: bool) -> None:
        self._moved()
        self._robot.set_jaw(open)

    def set_height(self, down: bool) -> None:
        self._moved()
        self._robot.set_height(down)

    def hold(self) -> None:
        self.holds.append(time.monotonic())
        self._robot.hold()


def _daemon(tmp_path, bias: float = -5.0):
    s, robot = spied_session(_model(tmp_path, bias), TimedRobot)  # what reaches the arm
    return Daemon(ServeConfig(port=0, abort_grace_s=GRACE_S), s).start(), s, robot


@pytest.fixture
def stuck(tmp_path):
    """A daemon whose session's perception (a camera read in the job's own thread) blocks."""
    d, s, robot = _daemon(tmp_path)
    blocking = Blocking(s.perceive_fn)
    s.perceive_fn = blocking
    yield d, robot, blocking
    blocking.release.set()
    d.close("test end")


def test_abort_holds_at_once_and_frees_the_daemon_when_the_camera_blocks(stuck) -> None:
    d, robot, perception = stuck
    perception.armed = True
    status, job = request(d, "POST", "/trial", {"seed": 1})
    assert status == 202
    assert perception.entered.wait(10.0), "the trial never perceived"
    time.sleep(0.1)
    assert request(d, "GET", f"/jobs/{job['id']}")[1]["state"] == "running"

    t_abort = time.monotonic()
    status, body = request(d, "POST", "/abort", {})
    assert status == 200 and body["aborted"] is True and body["job"] == job["id"]
    assert time.monotonic() - t_abort < 0.5
    assert any(0 <= h - t_abort < 0.1 for h in robot.holds), "no hold within a tick of /abort"
    # the stuck job is given up within the grace, marked, and the daemon says why
    wait_for(lambda: request(d, "GET", f"/jobs/{job['id']}")[1]["state"] != "running", 2.0)
    final = request(d, "GET", f"/jobs/{job['id']}")[1]
    assert final["aborted"] is True and final["state"] == "error"
    assert "did not return" in final["error"]
    daemon_view = request(d, "GET", "/status")[1]["daemon"]
    assert daemon_view["busy"] is False and daemon_view["stuck"]["job"] == job["id"]
    assert request(d, "GET", "/health")[1]["stuck"] is True
    status, body = request(d, "POST", "/subtask", {"kind": "pick", "block": 1})
    assert status == 503 and "stuck" in body["error"] and "holding" in body["error"]
    status, body = request(d, "POST", "/trial", {"seed": 1})
    assert status == 503 and "stuck" in body["error"]
    assert request(d, "POST", "/abort", {})[0] == 200  # still answered, still harmless

    # the read comes back: the worker ends without moving, and the daemon is usable again
    perception.armed = False
    perception.release.set()
    wait_for(lambda: request(d, "GET", "/status")[1]["daemon"]["stuck"] is None, 5.0)
    assert [m for m in robot.moves if m >= t_abort] == [], "the arm moved after the abort"
    assert request(d, "GET", f"/jobs/{job['id']}")[1]["state"] == "error"  # stays given up
    status, job2 = request(d, "POST", "/subtask", {"kind": "pick", "block": 0})
    assert status == 202 and job2["id"] == job["id"] + 1
    request(d, "POST", "/abort", {})


def test_a_blocked_policy_query_never_leaves_motion_refused_with_409(tmp_path) -> None:
    d, s, robot = _daemon(tmp_path)
    query = Blocking(s.policy.query)
    s.policy.query = query
    try:
        query.armed = True
        status, job = request(d, "POST", "/subtask", {"kind": "pick", "block": 0})
        assert status == 202
        assert query.entered.wait(10.0), "the correction never queried the policy"
        t_abort = time.monotonic()
        assert request(d, "POST", "/abort", {})[1]["aborted"] is True
        assert any(0 <= h - t_abort < 0.1 for h in robot.holds), "no hold within a tick"
        wait_for(lambda: request(d, "GET", f"/jobs/{job['id']}")[1]["state"] != "running", 2.0)
        # the servo gave the query up (its deadline) or the daemon gave the job up: either
        # way the next motion request is answered 202 or 503 with the reason, never 409
        query.armed = False
        t_next = time.monotonic()
        status, body = request(d, "POST", "/subtask", {"kind": "pick", "block": 0})
        assert status in (202, 503), body
        assert status == 202 or "stuck" in body["error"]
        assert [m for m in robot.moves if t_abort <= m < t_next] == [], "moved after the abort"
    finally:
        query.release.set()
        request(d, "POST", "/abort", {})
        d.close("test end")


def test_shutdown_does_not_wait_out_a_stuck_worker(stuck) -> None:
    d, robot, perception = stuck
    perception.armed = True
    assert request(d, "POST", "/subtask", {"kind": "pick", "block": 0})[0] == 202
    assert perception.entered.wait(10.0)
    t = time.monotonic()
    d.close("test")
    took = time.monotonic() - t
    assert any(0 <= h - t < 0.1 for h in robot.holds), "shutdown did not hold first"
    assert took < GRACE_S + 1.5, f"shutdown waited {took:.1f} s for a stuck worker"


def test_shutdown_does_not_wait_out_a_driver_call_that_blocks(tmp_path) -> None:
    """A motion call that never returns holds the gate's lock: the hold and the session's
    close must not wait for it (the default ``shutdown_timeout_s`` is 5 s)."""
    d, s, robot = _daemon(tmp_path)
    move = Blocking(robot.move_to)
    robot.move_to = move  # the driver's move, beneath the session's gate
    move.armed = True
    try:
        assert request(d, "POST", "/subtask", {"kind": "pick", "block": 0})[0] == 202
        assert move.entered.wait(10.0), "the pick never moved"
        t = time.monotonic()
        d.close("test")
        took = time.monotonic() - t
        assert any(0 <= h - t < 0.1 for h in robot.holds), "shutdown did not hold first"
        assert took < GRACE_S + 1.5, f"shutdown waited {took:.1f} s for a blocked driver call"
    finally:
        move.release.set()


SIGTERM_CHILD = """
import logging, sys, threading, time
import numpy as np
sys.path.insert(0, {tests!r})
from test_daemon import FakeSession, CountingCamera, WanderingPolicy
from deploy.core.clock import WallClock
from deploy.daemon import ServeConfig, serve
from deploy.policy.servo import ServoConfig, run_correction

log = logging.getLogger("blocked_session")

class ForeverCamera(CountingCamera):
    def read(self):
        log.info("camera read blocks")
        threading.Event().wait()

class BlockedSession(FakeSession):
    def run_subtask(self, *, kind, peg, block, abort):
        ForeverCamera().read()  # the perception's read, in the job's own thread
        return run_correction(self.robot, CountingCamera(), WanderingPolicy(), lambda r, c: r,
                              (0, 0), kind, clock=WallClock(), abort=abort,
                              cfg=ServoConfig(rate_hz=10.0))
    def abort(self):
        self.robot.hold()
        log.info("robot hold")

sys.exit(serve(ServeConfig(port=0, abort_grace_s={grace}), BlockedSession()))
"""


def test_sigterm_holds_first_then_exits_when_the_camera_blocks(tmp_path: Path) -> None:
    script = tmp_path / "serve_blocked.py"
    script.write_text(
        textwrap.dedent(SIGTERM_CHILD.format(tests=str(Path(__file__).parent), grace=GRACE_S))
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen(
        [sys.executable, str(script)], stderr=subprocess.PIPE, text=True, env=env
    )
    lines: list[str] = []
    try:
        port, deadline = None, time.monotonic() + 20
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if json.loads(line)["msg"] == "listening":
                port = json.loads(line)["port"]
        assert port, "".join(lines)
        d = type("D", (), {"address": ("127.0.0.1", port), "cfg": ServeConfig()})()
        assert request(d, "POST", "/subtask", {"kind": "pick", "block": 1})[0] == 202
        while "camera read blocks" not in lines[-1]:
            lines.append(proc.stderr.readline())
        t = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=15)[1]
        took = time.monotonic() - t
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    records = [json.loads(x) for x in lines + out.splitlines() if x.strip()]
    by_msg: dict[str, dict] = {}
    for r in records:
        by_msg.setdefault(r["msg"], r)  # the first of each
    assert by_msg["robot hold"]["ts"] - by_msg["signal"]["ts"] < 0.1  # held within a tick
    assert "shutdown complete; robot left holding" in by_msg
    assert took < 3.0, f"SIGTERM took {took:.1f} s with a blocked camera"
