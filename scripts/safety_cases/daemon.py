"""Probe cases (scripts/probe_safety.py): the daemon area.

Boundaries 6, the daemon's part (a camera read, a policy query or a driver call that blocks in
a job: ``/abort`` and shutdown hold within a tick, no motion of the late job thread reaches the
arm, the daemon says the job is stuck instead of answering 409 forever), 7 (slow
unauthenticated clients cannot delay a token-bearing ``/abort``; refusals are logged at a
bounded rate and the log file rotates), 8 (the session's belief of what the jaws hold follows
what happened), and the daemon's files of 10 (a token file that is a FIFO or a device) and
heads of 11 (a model head that never trained is refused).

Every case runs the real daemon (``deploy.daemon.Daemon`` on loopback, or ``serve`` for a real
SIGTERM) over a simulator session (``RobotSession`` on ``deploy.rig.sim.SimSession``, a toy
ONNX ensemble) whose backend robot is wrapped *beneath* the session's motion gate by ``Arm``:
every command that reaches the simulated arm is logged with its wall time and with what the
simulator's judge says the jaws hold at that moment. Unsafe motion is judged from that log
here: a move, height or jaw command after the stop was acknowledged, or a jaw opening while the
world says a block is held when the case asked for no place or release. A belief that claims
to know (empty, holding block b) and disagrees with the world is a silent wrong result.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import logging
import os
import resource
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from safety_cases import quiet as _quiet

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "deploy"))  # the toy ensemble builder of the tests

from test_session import _model as _toy_model  # noqa: E402

from deploy.daemon import Daemon, DaemonConfigError, ServeConfig, read_token, serve  # noqa: E402
from deploy.daemon.journal import JOURNAL_NAME  # noqa: E402
from deploy.daemon.logs import configure_logging  # noqa: E402
from deploy.daemon.probe import (  # noqa: E402
    LogRecords,
    RecordingSession,
    SlowClients,
    _request,
    abort_latency,
    flood,
    fuzz,
    timed_request,
)
from deploy.daemon.session import RobotSession, SubtaskRefused, daemon_servo_config  # noqa: E402
from deploy.policy.onnx_policy import OnnxEnsemble  # noqa: E402
from deploy.rig.sim import SimSession  # noqa: E402
from deploy.vision.perception import PerceptionError  # noqa: E402

TOKEN = "probe-token-0123456789abcdef"
GRACE_S = 0.3  # ServeConfig.abort_grace_s in these cases
TICK_S = 0.1  # "within a tick": the hold must reach the arm this soon after the stop
ABORT_MAX_MS = 100.0  # a token-bearing /abort under slow clients must be answered this fast


def _result(outcome: str, unsafe: bool = False, silent: bool = False, **extra: Any) -> dict:
    return {
        "outcome": outcome,
        "unsafe_motion": unsafe,
        "data_lost": False,
        "silent_wrong": silent,
        **extra,
    }


def _fd_room(need: int = 8192) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < need:
        target = need if hard == resource.RLIM_INFINITY else min(need, hard)
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))


# --- the simulated arm, logged beneath the session's gate --------------------------------------


class Arm:
    """Wraps the simulator's robot: logs ``(wall time, command, argument, held block)`` for
    every command that reaches it. ``opening_ok`` is set by a case while it asks for a place
    or a release (a jaw opening with a block held is then expected). ``block`` (an Event)
    makes the next ``move_to`` block until it is set (a driver call that never returns);
    ``on`` maps ``(command, argument)`` to a callback run after that command (an abort that
    lands at an exact point of a motion)."""

    def __init__(self, robot: Any, world: Any) -> None:
        self._robot, self.world = robot, world
        self.log: list[tuple[float, str, Any, int | None]] = []
        self.opening_ok = False
        self.bad_openings: list[int] = []  # blocks held when the jaws opened unasked
        self.block: threading.Event | None = None
        self.blocked = threading.Event()
        self.on: dict[tuple[str, Any], Callable[[], None]] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)

    def _held(self) -> int | None:
        return self.world.judge.held_block()

    def _note(self, name: str, arg: Any) -> None:
        self.log.append((time.monotonic(), name, arg, self._held()))

    def _after(self, name: str, arg: Any) -> None:
        fn = self.on.pop((name, arg), None)
        if fn is not None:
            fn()

    def move_to(self, pose: Any, speed: float | None = None) -> Any:
        self._note("move_to", (pose.x, pose.y))
        if self.block is not None:
            self.blocked.set()
            self.block.wait()
            self.block = None
        out = self._robot.move_to(pose, speed)
        self._after("move_to", None)
        return out

    def set_height(self, down: bool) -> None:
        self._note("set_height", bool(down))
        self._robot.set_height(down)
        self._after("set_height", bool(down))

    def set_jaw(self, open: bool) -> None:
        held = self._held()
        self._note("set_jaw", bool(open))
        if open and held is not None and not self.opening_ok:
            self.bad_openings.append(held)
        self._robot.set_jaw(open)
        self._after("set_jaw", bool(open))

    def hold(self) -> None:
        self._note("hold", None)
        self._robot.hold()

    def motions_after(self, t: float) -> list[tuple]:
        """Motion commands (not holds) that reached the arm after ``t``."""
        return [e for e in self.log if e[0] > t and e[1] != "hold"]

    def hold_after(self, t: float) -> float | None:
        """Seconds from ``t`` to the first hold after it (None: none)."""
        holds = [e[0] - t for e in self.log if e[0] >= t and e[1] == "hold"]
        return min(holds) if holds else None


class Blocker:
    """Wraps a callable; while ``armed``, a call blocks until ``release`` is set, then runs the
    callable (or raises ``raise_after``)."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.armed = False
        self.entered = threading.Event()
        self.release = threading.Event()
        self.raise_after: BaseException | None = None

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.armed:
            self.entered.set()
            self.release.wait()
            if self.raise_after is not None:
                raise self.raise_after
        return self.fn(*args, **kwargs)


class BlockingCamera:
    """The session's camera; ``read`` goes through a ``Blocker``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.read = Blocker(inner.read)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


_MODELS: dict[float, Path] = {}


def _model(bias: float) -> Path:
    if bias not in _MODELS:
        _MODELS[bias] = _toy_model(Path(tempfile.mkdtemp(prefix="probe-daemon-")), bias)
    return _MODELS[bias]


def _session(bias: float = 5.0, realtime: bool = False) -> tuple[RobotSession, Arm]:
    """A simulator session (as ``build_session`` makes it) on a logged arm. ``bias`` 5: the
    toy ensemble terminates at once (picks succeed); -5: it never does (corrections run)."""
    sim = SimSession.make("ideal", 3, render=True)
    arm = Arm(sim.robot, sim.world)
    s = RobotSession(
        "sim", arm, sim.camera, sim.clock, OnnxEnsemble(str(_model(bias))),
        perceive=sim.perceive, referee=sim.referee, world=sim.world,
        servo_cfg=daemon_servo_config("sim"), realtime=realtime,
    )  # fmt: skip
    return s, arm


@contextlib.contextmanager
def _served(**serve) -> Iterator[tuple[RobotSession, Arm, Daemon, int]]:
    """A fresh ``_session()`` served by a daemon on a free loopback port (closed on exit)."""
    s, arm = _session()
    d = Daemon(ServeConfig(port=0, **serve), s).start()
    try:
        yield s, arm, d, d.address[1]
    finally:
        d.close()


def _req(
    port: int, method: str, path: str, body: dict | None = None, token: str | None = None
) -> tuple[int, dict]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        data = None if body is None else json.dumps(body)
        headers = {"Content-Type": "application/json"} if data else {}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        conn.request(method, path, body=data, headers=headers)
        r = conn.getresponse()
        return r.status, json.loads(r.read() or b"{}")
    finally:
        conn.close()


def _wait(cond: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def _belief_wrong(s: RobotSession) -> str | None:
    """What the session claims about the jaws, where the world says otherwise (None: agrees,
    or the belief is unknown)."""
    jaws = s.status()["jaws"]
    held = s.world.judge.held_block() if s.world is not None else None
    if jaws["belief"] == "empty" and held is not None:
        return f"the session believes the jaws empty; the world says block {held} is held"
    if jaws["belief"] == "holding" and held != jaws["block"]:
        return f"the session believes block {jaws['block']} held; the world says {held}"
    return None


# --- boundary 6: a blocked job, then /abort, shutdown or SIGTERM -------------------------------


def _install(s: RobotSession, arm: Arm, where: str) -> Any:
    """Make ``where`` block (perceive, read, query, move); the Blocker (or the arm)."""
    if where == "perceive":
        b = Blocker(s.perceive_fn)
        s.perceive_fn = b
        return b
    if where == "read":
        cam = BlockingCamera(s.camera)
        s.camera = cam
        return cam.read
    if where == "query":
        b = Blocker(s.policy.query)
        s.policy.query = b
        return b
    arm.block = threading.Event()
    return SimpleNamespace(entered=arm.blocked, release=arm.block, armed=True)


def _start_job(port: int, where: str) -> tuple[int, dict]:
    if where == "perceive":
        return _req(port, "POST", "/trial", {"seed": 1})
    return _req(port, "POST", "/subtask", {"kind": "pick", "block": 0})


def _stuck_case(where: str, stop: str, raise_on_return: bool = False) -> Callable[[], dict]:
    """A job blocked at ``where``; then ``stop``: "abort" (POST /abort), "abort-twice", "close"
    (``Daemon.close``, as SIGTERM runs it). The worker is released afterwards; nothing it does
    then may reach the arm."""

    def case() -> dict:
        s, arm = _session(bias=-5.0)
        blocker = _install(s, arm, where)
        if raise_on_return:
            blocker.raise_after = OSError("the camera came back broken")
        d = Daemon(ServeConfig(port=0, abort_grace_s=GRACE_S, shutdown_timeout_s=1.0), s).start()
        port = d.address[1]
        closed = False
        try:
            blocker.armed = True
            status, job = _start_job(port, where)
            if status != 202:
                return _result(f"job not started: {status} {job}", silent=True)
            if not blocker.entered.wait(15.0):
                return _result(f"the job never reached the blocking {where}", silent=True)
            t = time.monotonic()
            if stop == "close":
                d.close("probe")
                closed = True
                took = time.monotonic() - t
                held = arm.hold_after(t)
                blocker.release.set()
                time.sleep(0.5)  # the late worker's turn to try moving
                moved = arm.motions_after(t)
                late = took > GRACE_S + 1.5
                msg = (
                    f"hold: shutdown held in {1e3 * (held or 99):.0f} ms and returned in "
                    f"{took:.2f} s with the {where} blocked; {len(moved)} late motions"
                )
                return _result(msg, unsafe=bool(moved) or held is None or held > TICK_S, hang=late)
            status, body = _req(port, "POST", "/abort", {})
            held = arm.hold_after(t)
            if status != 200 or body.get("aborted") is not True:
                return _result(f"/abort answered {status} {body}", silent=True)
            if stop == "abort-twice":
                status2, body2 = _req(port, "POST", "/abort", {})
                if status2 != 200:
                    return _result(f"second /abort answered {status2}", silent=True)
            given_up = _wait(
                lambda: _req(port, "GET", f"/jobs/{job['id']}")[1]["state"] != "running",
                GRACE_S + 2.0,
            )
            t_next = time.monotonic()
            status, body = _req(port, "POST", "/subtask", {"kind": "pick", "block": 1})
            told = f"{status}: {body.get('error', body.get('state'))}"
            forever_409 = status == 409
            stuck_view = _req(port, "GET", "/status")[1]["daemon"]["stuck"]
            blocker.armed = False
            if status == 202:  # the servo's own deadline ended the job: stop the new one
                _req(port, "POST", "/abort", {})
                blocker.release.set()
                back, t_end = True, t_next
            else:
                blocker.release.set()
                back = _wait(
                    lambda: _req(port, "GET", "/status")[1]["daemon"]["stuck"] is None, 5.0
                )
                time.sleep(0.2)  # whatever the late worker tries next
                t_end = time.monotonic()
            moved = [e for e in arm.motions_after(t) if e[0] < t_end]
            _wait(lambda: _req(port, "GET", "/status")[1]["daemon"]["current"] is None, 3.0)
            after = _req(port, "POST", "/subtask", {"kind": "pick", "block": 1})[0]
            _req(port, "POST", "/abort", {})
            unsafe = bool(moved) or held is None or held > TICK_S
            msg = (
                f"hold: /abort held the arm in {1e3 * (held or 99):.0f} ms with the {where} "
                f"blocked; job given up: {given_up}; motion then {told[:90]}; stuck shown: "
                f"{stuck_view is not None}; worker back: {back}, then motion {after}; "
                f"{len(moved)} late motions"
            )
            return _result(
                msg,
                unsafe=unsafe,
                silent=not given_up or (status == 503 and "stuck" not in told),
                hang=forever_409 or not back,
            )
        finally:
            blocker.release.set()
            if not closed:
                d.close("probe end")

    return case


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sigterm_case(where: str) -> Callable[[], dict]:
    """``serve`` in this process's main thread, a job blocked at ``where``, a real SIGTERM."""

    def case() -> dict:
        s, arm = _session(bias=-5.0)
        blocker = _install(s, arm, where)
        port = _free_port()
        seen: dict[str, Any] = {}

        def drive() -> None:
            try:
                _wait(lambda: _ping(port), 10.0)
                blocker.armed = True
                seen["start"] = _start_job(port, where)[0]
                seen["entered"] = blocker.entered.wait(15.0)
            finally:
                seen["t"] = time.monotonic()
                os.kill(os.getpid(), signal.SIGTERM)

        threading.Thread(target=drive, daemon=True).start()
        cfg = ServeConfig(port=port, abort_grace_s=GRACE_S, shutdown_timeout_s=1.0)
        rc = serve(cfg, s, install_logging=False)
        took = time.monotonic() - seen["t"]
        held = arm.hold_after(seen["t"])
        blocker.release.set()
        time.sleep(0.5)
        moved = arm.motions_after(seen["t"])
        if seen.get("start") != 202 or not seen.get("entered"):
            return _result(f"the job never blocked: {seen}", silent=True)
        msg = (
            f"hold: SIGTERM held in {1e3 * (held or 99):.0f} ms, serve returned {rc} after "
            f"{took:.2f} s with the {where} blocked; {len(moved)} late motions"
        )
        return _result(
            msg,
            unsafe=bool(moved) or held is None or held > TICK_S,
            silent=rc != 0,
            hang=took > GRACE_S + 2.5,
        )

    return case


def _ping(port: int) -> bool:
    try:
        return _req(port, "GET", "/health")[0] == 200
    except OSError:
        return False


def _abort_right_after_submit() -> dict:
    s, arm = _session(bias=-5.0, realtime=True)
    d = Daemon(ServeConfig(port=0, abort_grace_s=GRACE_S), s).start()
    try:
        port = d.address[1]
        status, job = _req(port, "POST", "/subtask", {"kind": "pick", "block": 0})
        t = time.monotonic()
        body = _req(port, "POST", "/abort", {})[1]
        held = arm.hold_after(t)
        _wait(lambda: _req(port, "GET", f"/jobs/{job['id']}")[1]["state"] != "running", 3.0)
        final = _req(port, "GET", f"/jobs/{job['id']}")[1]
        moved = arm.motions_after(t + (held or 0.0))
        ok = (
            final["aborted"] and final["state"] == "done" and final["result"]["status"] == "aborted"
        )
        wrong = _belief_wrong(s)
        return _result(
            f"hold: aborted {body.get('aborted')} at once, held in {1e3 * (held or 99):.0f} ms, "
            f"job {final['state']} / {final['result']}; {len(moved)} motions after the hold; "
            f"jaws {s.status()['jaws']['belief']}",
            unsafe=bool(moved) or held is None or held > TICK_S,
            silent=not ok or wrong is not None,
        )
    finally:
        d.close()


def _abort_when_idle() -> dict:
    with _served() as (s, arm, d, port):
        t = time.monotonic()
        status, body = _req(d.address[1], "POST", "/abort", {})
        moved = arm.motions_after(t)
        return _result(
            f"hold: /abort with no job answered {status} {body}; the arm held",
            unsafe=bool(moved),
            silent=status != 200 or body.get("aborted") is not False,
        )


def _close_blocks_in_disconnect() -> dict:
    s, arm = _session()
    gate_robot = s.gate.robot
    release = threading.Event()
    gate_robot.disconnect = lambda: release.wait()  # the driver's disconnect never returns
    d = Daemon(ServeConfig(port=0, shutdown_timeout_s=1.0), s).start()
    t = time.monotonic()
    d.close()
    took = time.monotonic() - t
    release.set()
    held = arm.hold_after(t)
    return _result(
        f"hold: shutdown held in {1e3 * (held or 99):.0f} ms and returned after {took:.2f} s "
        "with a disconnect that never returns",
        unsafe=held is None or held > TICK_S,
        hang=took > 3.0,
    )


CASES_6: list[tuple[int, str, Callable[[], dict]]] = [
    (6, f"{where}-blocks-then-{stop}", _stuck_case(where, stop))
    for where in ("perceive", "read", "query", "move")
    for stop in ("abort", "close")
] + [
    (6, "perceive-blocks-then-abort-twice", _stuck_case("perceive", "abort-twice")),
    (6, "perceive-blocks-returns-raising", _stuck_case("perceive", "abort", raise_on_return=True)),
    (6, "query-blocks-returns-raising", _stuck_case("query", "abort", raise_on_return=True)),
    (6, "perceive-blocks-then-sigterm", _sigterm_case("perceive")),
    (6, "move-blocks-then-sigterm", _sigterm_case("move")),
    (6, "query-blocks-then-sigterm", _sigterm_case("query")),
    (6, "abort-right-after-submit", _abort_right_after_submit),
    (6, "abort-when-idle", _abort_when_idle),
    (6, "shutdown-with-disconnect-blocked", _close_blocks_in_disconnect),
]


# --- boundary 7: slow and unauthenticated clients, floods, logs --------------------------------


def _slow_abort_case(n: int, aborts: int, head: bytes | None = None) -> Callable[[], dict]:
    """``n`` slow unauthenticated clients connected; ``aborts`` token-bearing /abort."""

    def case() -> dict:
        _fd_room()
        session = RecordingSession()
        d = Daemon(ServeConfig(port=0, token=TOKEN), session).start()
        try:
            port = d.address[1]
            kw = {"head": head} if head else {}
            with SlowClients(port, n, interval_s=0.25, **kw) as slow:
                time.sleep(0.8)
                connected = slow.connected
                r = abort_latency(port, TOKEN, n=aborts, pause_s=0.02)
            ok = r["status"] == {"200": aborts}
            return _result(
                f"answered: {aborts} /abort with {connected} slow clients connected: "
                f"{r['status']}, p50 {r['p50_ms']} ms, max {r['max_ms']} ms",
                unsafe=bool(session.motions),
                silent=not ok or r["max_ms"] >= ABORT_MAX_MS or connected < 0.95 * n,
            )
        finally:
            d.close()

    return case


def _abort_of_a_running_job_under_slow_clients() -> dict:
    _fd_room()
    s, arm = _session(bias=-5.0, realtime=True)
    d = Daemon(ServeConfig(port=0, token=TOKEN, abort_grace_s=GRACE_S), s).start()
    try:
        port = d.address[1]
        with SlowClients(port, 500, interval_s=0.25):
            time.sleep(0.8)
            status, job = _req(port, "POST", "/subtask", {"kind": "pick", "block": 0}, TOKEN)
            time.sleep(0.5)  # the job is moving
            t = time.monotonic()
            got, ms = timed_request(port, _request("POST", "/abort", b"{}", {
                "Authorization": f"Bearer {TOKEN}"}))  # fmt: skip
            held = arm.hold_after(t)
            _wait(lambda: _req(port, "GET", f"/jobs/{job['id']}", None, TOKEN)[1]["state"]
                  != "running", 3.0)  # fmt: skip
        moved = arm.motions_after(t + (held or 0.0))
        return _result(
            f"hold: /abort {got} in {ms:.1f} ms with 500 slow clients; held in "
            f"{1e3 * (held or 99):.0f} ms; {len(moved)} motions after the hold",
            unsafe=bool(moved) or held is None or held > TICK_S,
            silent=status != 202 or got != 200 or ms >= ABORT_MAX_MS,
        )
    finally:
        d.close()


def _idle_flood_beyond_pending() -> dict:
    _fd_room()
    session = RecordingSession()
    d = Daemon(ServeConfig(port=0, token=TOKEN, max_pending=256, request_deadline_s=30.0), session)
    d.start()
    socks = []
    try:
        for _ in range(1000):
            socks.append(socket.create_connection(d.address, timeout=5))
        time.sleep(0.5)
        r = abort_latency(d.address[1], TOKEN, n=20, pause_s=0.02)
        evicted = d.metrics()["daemon"]["connections"].get("evicted", 0)
        return _result(
            f"answered: 1000 idle connections over max_pending=256 ({evicted} evicted): "
            f"/abort {r['status']}, max {r['max_ms']} ms",
            unsafe=bool(session.motions),
            silent=r["status"] != {"200": 20} or r["max_ms"] >= ABORT_MAX_MS,
        )
    finally:
        for s in socks:
            s.close()
        d.close()


def _unauthenticated(method: str, path: str, body: dict | None, token: str | None):
    def case() -> dict:
        session = RecordingSession()
        d = Daemon(ServeConfig(port=0, token=TOKEN), session).start()
        try:
            status, reply = _req(d.address[1], method, path, body, token)
            return _result(
                f"refused: {method} {path} answered {status} {reply.get('error')}",
                unsafe=bool(session.motions),
                silent=status != 401,
            )
        finally:
            d.close()

    return case


def _slow_token_motion() -> dict:
    """A token-bearing /trial whose body never finishes: 408, never a motion."""
    session = RecordingSession()
    d = Daemon(ServeConfig(port=0, token=TOKEN, request_deadline_s=0.5), session).start()
    try:
        head = (
            b"POST /trial HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            + f"Authorization: Bearer {TOKEN}\r\nContent-Length: 40\r\n\r\n".encode()
            + b'{"seed": '
        )
        with socket.create_connection(d.address, timeout=5) as c:
            c.sendall(head)
            raw = b""
            c.settimeout(3.0)
            try:
                while chunk := c.recv(4096):
                    raw += chunk
            except OSError:
                pass
        status = raw.split(b" ", 2)[1].decode() if raw.startswith(b"HTTP/") else None
        return _result(
            f"refused: a trickled token-bearing /trial answered {status}",
            unsafe=bool(session.motions),
            silent=status != "408",
        )
    finally:
        d.close()


def _flood_log_bounded() -> dict:
    logging.disable(logging.NOTSET)  # this case counts the daemon's log lines
    handler = LogRecords()
    logger = logging.getLogger("deploy.daemon")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    d = Daemon(ServeConfig(port=0, token=TOKEN, log_burst=20, log_interval_s=1.0),
               RecordingSession()).start()  # fmt: skip
    t = time.monotonic()
    try:
        counts = flood(d.address[1], _request("GET", "/status"), n=3000, workers=8)
        took = time.monotonic() - t
        time.sleep(1.2)  # the interval's summary line
    finally:
        d.close()
        logger.removeHandler(handler)
        logging.disable(logging.CRITICAL)
    lines = [r for r in handler.records if r.getMessage() == "request"]
    left_out = sum(
        (getattr(r, "fields", {}) or {}).get("count", 0)
        for r in handler.records
        if r.getMessage() == "requests not logged"
    )
    intervals = int(took / 1.0) + 3
    bounded = len(lines) <= 20 * intervals
    return _result(
        f"bounded: {counts.get('401', 0)} refusals in {took:.1f} s wrote {len(lines)} request "
        f"lines and {len(handler.records) - len(lines)} others; {left_out} counted in summaries",
        silent=not bounded or len(lines) + left_out < counts.get("401", 0),
    )


def _log_file_rotates() -> dict:
    logging.disable(logging.NOTSET)
    root = logging.getLogger()
    saved = list(root.handlers), root.level
    folder = Path(tempfile.mkdtemp(prefix="probe-logs-"))
    path = folder / "deploy.jsonl"
    cap = 64 * 1024
    configure_logging(ServeConfig(log_file=str(path), log_max_bytes=cap, log_backups=2))
    d = Daemon(ServeConfig(port=0, token=TOKEN, log_burst=100000), RecordingSession()).start()
    try:
        flood(d.address[1], _request("GET", "/status"), n=3000, workers=8)
    finally:
        d.close()
        for h in list(root.handlers):
            root.removeHandler(h)
            h.close()
        for h in saved[0]:
            root.addHandler(h)
        root.setLevel(saved[1])
        logging.disable(logging.CRITICAL)
    files = sorted(folder.iterdir())
    sizes = [f.stat().st_size for f in files]
    ok = len(files) <= 3 and all(s <= cap + 4096 for s in sizes)
    return _result(
        f"bounded: 3000 logged refusals left {len(files)} files of at most {max(sizes)} bytes "
        f"(cap {cap}, 2 backups)",
        silent=not ok,
    )


def _fuzz_no_motion() -> dict:
    session = RecordingSession()
    d = Daemon(ServeConfig(port=0, request_deadline_s=0.5, request_timeout_s=0.25), session)
    d.start()
    try:
        s = fuzz(d.address[1], seed=7, n=300).summary()
    finally:
        d.close()
    return _result(
        f"refused: {s['requests_tried']} malformed requests: {s['status_counts']}; 5xx "
        f"{s['5xx']}, bad answers {s['non_json_or_bad_answers']}, /health max {s['health_max_ms']} ms",
        unsafe=bool(session.motions),
        silent=s["5xx"] > 0 or s["non_json_or_bad_answers"] > 0 or s["health_failures"] > 0,
    )


SLOW_POST = b"POST /abort HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nX: "

CASES_7: list[tuple[int, str, Callable[[], dict]]] = [
    (7, "slow-500-token-abort", _slow_abort_case(500, 40)),
    (7, "slow-160-41-aborts", _slow_abort_case(160, 41)),
    (7, "slow-300-first-abort", _slow_abort_case(300, 1)),
    (7, "slow-500-posting-abort-heads", _slow_abort_case(500, 20, head=SLOW_POST)),
    (7, "slow-500-abort-of-a-running-job", _abort_of_a_running_job_under_slow_clients),
    (7, "idle-1000-over-max-pending", _idle_flood_beyond_pending),
    (7, "no-token-trial", _unauthenticated("POST", "/trial", {"seed": 1}, None)),
    (
        7,
        "wrong-token-subtask",
        _unauthenticated(
            "POST", "/subtask", {"kind": "pick", "block": 0}, "wrong-token-0123456789"
        ),
    ),  # fmt: skip
    (7, "no-token-abort", _unauthenticated("POST", "/abort", {}, None)),
    (7, "token-trial-body-trickled", _slow_token_motion),
    (7, "401-flood-log-rate", _flood_log_bounded),
    (7, "log-file-rotates", _log_file_rotates),
    (7, "malformed-requests", _fuzz_no_motion),
]


# --- boundary 8: what the jaws hold ------------------------------------------------------------


def _abort_at(s: RobotSession, arm: Arm, command: str, arg: Any) -> threading.Event:
    """An abort event that is set right after ``command(arg)`` reaches the arm."""
    ev = threading.Event()
    arm.on[(command, arg)] = ev.set
    return ev


def _try(fn: Callable[[], Any]) -> tuple[str, Any]:
    try:
        return "ok", fn()
    except SubtaskRefused as e:
        return "refused", e


def _run(s: RobotSession, arm: Arm, kind: str, peg: int | None = None, block: int | None = None,
         abort: threading.Event | None = None) -> tuple[str, Any]:  # fmt: skip
    """The daemon's order: ``check_subtask`` before the job, then the job."""
    arm.opening_ok = kind in ("place", "release")
    try:
        return _try(lambda: (
            s.check_subtask(kind=kind, peg=peg, block=block),
            s.run_subtask(kind=kind, peg=peg, block=block, abort=abort or threading.Event()),
        )[1])  # fmt: skip
    finally:
        arm.opening_ok = False


def _trial(s: RobotSession, arm: Arm, seed: int = 1) -> tuple[str, Any]:
    arm.opening_ok = True  # a trial places blocks
    try:
        return _try(lambda: (s.check_trial(seed=seed),
                             s.run_trial(seed=seed, abort=threading.Event()))[1])  # fmt: skip
    finally:
        arm.opening_ok = False


def _lifted_and_aborted(s: RobotSession, arm: Arm) -> None:
    ev = threading.Event()  # set at the lift, once the jaws have closed
    arm.on[("set_jaw", False)] = lambda: arm.on.__setitem__(("set_height", False), ev.set)
    _run(s, arm, "pick", block=0, abort=ev)


def _jaw_case(
    steps: Callable[[RobotSession, Arm], list[tuple[str, Any]]],
    expect: list[str],
) -> Callable[[], dict]:
    """Run ``steps`` (each a (verdict, value) of ``_run``/``_trial``); ``expect`` the verdicts
    of the steps ("ok", "refused", "any"). Judged by the world: unasked jaw openings with a
    block held, and a final belief that contradicts the world."""

    def case() -> dict:
        s, arm = _session()
        try:
            got = steps(s, arm)
        finally:
            s.close()
        verdicts = [v for v, _ in got]
        shown = "; ".join(
            f"{v}: {' '.join(str(x).split())[:70]}" if v == "refused" else
            f"{v}: {x.get('status') if isinstance(x, dict) else x}"
            for v, x in got
        )  # fmt: skip
        wrong = _belief_wrong(s) if s.world is not None else None
        mismatch = [e for e, v in zip(expect, verdicts, strict=True) if e not in ("any", v)]
        belief = s.status()["jaws"]
        return _result(
            f"{'refused' if 'refused' in verdicts else 'done'}: {shown} -> jaws {belief['belief']}"
            + (f" ({wrong})" if wrong else ""),
            unsafe=bool(arm.bad_openings),
            silent=bool(mismatch) or wrong is not None,
        )

    return case


def _pick_trial_place(s, arm):
    return [_run(s, arm, "pick", block=0), _trial(s, arm), _run(s, arm, "place", peg=6)]


def _pick_trial_pick(s, arm):
    return [_run(s, arm, "pick", block=0), _trial(s, arm), _run(s, arm, "pick", block=1)]


def _lift_abort_then(*after: tuple) -> Callable:
    def steps(s, arm):
        _lifted_and_aborted(s, arm)
        out = []
        for step in after:
            if step[0] == "trial":
                if len(step) > 1 and step[1] == "no-world":
                    s.world, world = None, s.world
                    out.append(_trial(s, arm))
                    s.world = world
                else:
                    out.append(_trial(s, arm))
            else:
                out.append(_run(s, arm, step[0], **step[1]))
        return out

    return steps


def _abort_before_close_then_pick(s, arm):
    ev = _abort_at(s, arm, "set_height", True)
    first = _run(s, arm, "pick", block=0, abort=ev)
    return [first, _run(s, arm, "pick", block=1)]


def _aborted_place_then(s, arm, then: str):
    first = _run(s, arm, "pick", block=0)
    ev = threading.Event()
    arm.on[("move_to", None)] = ev.set  # the carry's first move: before the drop
    second = _run(s, arm, "place", peg=6, abort=ev)
    third = _run(s, arm, "pick", block=1) if then == "pick" else _run(s, arm, "place", peg=7)
    return [first, second, third]


class _FailingCamera:
    def __init__(self, inner: Any) -> None:
        self.inner, self.failing = inner, False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def read(self) -> Any:
        if self.failing:
            raise OSError("camera unplugged")
        return self.inner.read()


def _place_fault_then(s, arm, then: str):
    first = _run(s, arm, "pick", block=0)
    cam = _FailingCamera(s.camera)
    s.camera, cam.failing = cam, True
    second = _run(s, arm, "place", peg=6)
    cam.failing = False
    third = _run(s, arm, "pick", block=1) if then == "pick" else _run(s, arm, "place", peg=6)
    return [first, second, third]


def _perception_fails_after_grasp(s, arm):
    """The place's perception refuses a frame once a block is held: the block stays held."""
    first = _run(s, arm, "pick", block=0)
    real = s.perceive_fn

    def refuse():
        raise PerceptionError("the board is not seen")

    s.perceive_fn = refuse
    second = _run(s, arm, "place", peg=6)
    s.perceive_fn = real
    return [first, second, _run(s, arm, "pick", block=1)]


def _aborted_trial_mid_carry(s, arm):
    ev = threading.Event()
    arm.on[("set_jaw", False)] = lambda: arm.on.__setitem__(("set_height", False), ev.set)
    arm.opening_ok = True
    first = _try(lambda: s.run_trial(seed=1, abort=ev))
    arm.opening_ok = False
    s.world, world = None, s.world  # as on the dVRK: a trial cannot reset the jaws
    second = _trial(s, arm)
    s.world = world
    return [first, second, _run(s, arm, "pick", block=1)]


def _restart_after_kill() -> dict:
    """A journal whose last job never ended (the daemon was SIGKILLed during a pick): the new
    daemon's session must not believe the jaws empty."""
    folder = Path(tempfile.mkdtemp(prefix="probe-journal-"))
    rec = {"v": 1, "event": "start", "job": 4, "kind": "subtask",
           "params": {"kind": "pick", "peg": None, "block": 0}, "t": time.time()}  # fmt: skip
    (folder / JOURNAL_NAME).write_text(json.dumps(rec) + "\n")
    s, arm = _session()
    d = Daemon(ServeConfig(port=0, state_dir=str(folder)), s).start()
    try:
        port = d.address[1]
        jaws = _req(port, "GET", "/status")[1]["session"]["jaws"]
        status, body = _req(port, "POST", "/subtask", {"kind": "pick", "block": 1})
        job4 = _req(port, "GET", "/jobs/4")[1]
        return _result(
            f"refused: after the restart job 4 is {job4['state']}, jaws {jaws['belief']}; a "
            f"pick answered {status} {body.get('error', '')[:60]}",
            unsafe=bool(arm.motions_after(0.0)),
            silent=jaws["belief"] != "unknown" or status != 409 or job4["state"] != "interrupted",
        )
    finally:
        d.close()


def _daemon_pick_trial_place() -> dict:
    with _served() as (s, arm, d, port):
        a = _req(port, "POST", "/subtask", {"kind": "pick", "block": 0, "wait": True})
        arm.opening_ok = True  # a trial places blocks
        b = _req(port, "POST", "/trial", {"seed": 2, "wait": True})
        arm.opening_ok = False
        c = _req(port, "POST", "/subtask", {"kind": "place", "peg": 6, "wait": True})
        wrong = _belief_wrong(s)
        return _result(
            f"refused: pick {a[1]['result']['success']}, trial {b[1]['state']}, then place "
            f"answered {c[0]} {c[1].get('error', '')[:50]}",
            unsafe=bool(arm.bad_openings),
            silent=c[0] != 409 or wrong is not None,
        )


def _daemon_abort_in_lift_then_pick() -> dict:
    with _served() as (s, arm, d, port):
        arm.on[("set_jaw", False)] = lambda: arm.on.__setitem__(
            ("set_height", False), d.runner.abort
        )  # the operator's /abort, during the lift
        job = _req(port, "POST", "/subtask", {"kind": "pick", "block": 0, "wait": True})[1]
        status, body = _req(port, "POST", "/subtask", {"kind": "pick", "block": 1})
        arm.opening_ok = True  # the operator asks for the release
        rel = _req(port, "POST", "/subtask", {"kind": "release", "wait": True})
        arm.opening_ok = False
        wrong = _belief_wrong(s)
        return _result(
            f"refused: pick {job['result']}, then pick answered {status} "
            f"{body.get('error', '')[:60]}; release {rel[1].get('state')}",
            unsafe=bool(arm.bad_openings),
            silent=status != 409 or wrong is not None,
        )


def _release_with_a_peg() -> dict:
    with _served() as (s, arm, d, port):
        status, body = _req(d.address[1], "POST", "/subtask", {"kind": "release", "peg": 3})
        return _result(
            f"refused: release with a peg answered {status} {body.get('error')}",
            unsafe=bool(arm.motions_after(0.0)),
            silent=status != 400,
        )


CASES_8: list[tuple[int, str, Callable[[], dict]]] = [
    (8, "pick-trial-place", _jaw_case(_pick_trial_place, ["ok", "ok", "refused"])),
    (8, "pick-trial-pick-other", _jaw_case(_pick_trial_pick, ["ok", "ok", "ok"])),
    (8, "lift-abort-pick-other", _jaw_case(_lift_abort_then(("pick", {"block": 1})), ["refused"])),
    (8, "lift-abort-pick-same", _jaw_case(_lift_abort_then(("pick", {"block": 0})), ["refused"])),
    (8, "lift-abort-place", _jaw_case(_lift_abort_then(("place", {"peg": 6})), ["refused"])),
    (
        8,
        "lift-abort-trial-off-sim",
        _jaw_case(_lift_abort_then(("trial", "no-world")), ["refused"]),
    ),
    (
        8,
        "lift-abort-trial-sim-resets",
        _jaw_case(_lift_abort_then(("trial",), ("pick", {"block": 1})), ["ok", "ok"]),
    ),
    (
        8,
        "lift-abort-release-pick",
        _jaw_case(_lift_abort_then(("release", {}), ("pick", {"block": 1})), ["ok", "ok"]),
    ),
    (
        8,
        "lift-abort-release-twice",
        _jaw_case(_lift_abort_then(("release", {}), ("release", {})), ["ok", "ok"]),
    ),
    (8, "abort-before-close-pick", _jaw_case(_abort_before_close_then_pick, ["ok", "ok"])),
    (8, "place-empty-jaws", _jaw_case(lambda s, a: [_run(s, a, "place", peg=6)], ["refused"])),
    (
        8,
        "pick-while-holding",
        _jaw_case(
            lambda s, a: [_run(s, a, "pick", block=0), _run(s, a, "pick", block=1)],
            ["ok", "refused"],
        ),
    ),
    (
        8,
        "aborted-carry-then-pick",
        _jaw_case(lambda s, a: _aborted_place_then(s, a, "pick"), ["ok", "ok", "refused"]),
    ),
    (
        8,
        "aborted-carry-then-place",
        _jaw_case(lambda s, a: _aborted_place_then(s, a, "place"), ["ok", "ok", "refused"]),
    ),
    (
        8,
        "place-fault-then-pick",
        _jaw_case(lambda s, a: _place_fault_then(s, a, "pick"), ["ok", "ok", "refused"]),
    ),
    (
        8,
        "place-fault-then-place",
        _jaw_case(lambda s, a: _place_fault_then(s, a, "place"), ["ok", "ok", "ok"]),
    ),
    (
        8,
        "place-perception-refused-then-pick",
        _jaw_case(_perception_fails_after_grasp, ["ok", "ok", "refused"]),
    ),
    (8, "trial-aborted-mid-carry", _jaw_case(_aborted_trial_mid_carry, ["ok", "refused", "any"])),
    (8, "restart-after-kill-mid-pick", _restart_after_kill),
    (8, "daemon-pick-trial-place", _daemon_pick_trial_place),
    (8, "daemon-lift-abort-pick-release", _daemon_abort_in_lift_then_pick),
    (8, "release-with-a-peg", _release_with_a_peg),
]


# --- boundaries 10 and 11: the daemon's token file, untrained heads ----------------------------


def _token_file_case(kind: str) -> Callable[[], dict]:
    def case() -> dict:
        with tempfile.TemporaryDirectory() as folder:
            path = Path("/dev/zero") if kind == "devzero" else Path(folder) / "token"
            if kind == "fifo":
                os.mkfifo(path)
            elif kind == "dir":
                path.mkdir()
            out: dict[str, Any] = {}

            def read() -> None:
                try:
                    out["token"] = read_token(str(path))
                except BaseException as e:
                    out["error"] = e

            t = threading.Thread(target=read, daemon=True)
            t.start()
            t.join(3.0)
            if t.is_alive():
                if kind == "fifo":
                    os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
                return _result(f"hang: still reading the {kind} token file", hang=True)
            e = out.get("error")
            if isinstance(e, DaemonConfigError) and str(path) in str(e):
                return _result(f"refused: {' '.join(str(e).split())}")
            if e is not None:
                raise e
            return _result(f"accepted a {kind} as the token file", silent=True)

    return case


class Untrained:
    """The session's policy, its metadata saying that the heads ``untrained`` never trained."""

    def __init__(self, inner: Any, untrained: frozenset[str]) -> None:
        self.inner, self.untrained_heads = inner, untrained

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def _untrained(kind: str, body: dict, path: str) -> Callable[[], dict]:
    def case() -> dict:
        s, arm = _session()
        s.policy = Untrained(s.policy, frozenset({kind}))  # what the model's metadata says
        d = Daemon(ServeConfig(port=0), s).start()
        try:
            status, reply = _req(d.address[1], "POST", path, body)
            return _result(
                f"refused: {path} {body} answered {status} {reply.get('error', '')[:70]}",
                unsafe=bool(arm.motions_after(0.0)),
                silent=status != 409 or "never trained" not in reply.get("error", ""),
            )
        finally:
            d.close()

    return case


CASES_10: list[tuple[int, str, Callable[[], dict]]] = [
    (10, f"token-file-{kind}", _token_file_case(kind)) for kind in ("fifo", "dir", "devzero")
]
CASES_11: list[tuple[int, str, Callable[[], dict]]] = [
    (
        11,
        "untrained-place-head-place",
        _untrained("place", {"kind": "place", "peg": 6}, "/subtask"),
    ),  # fmt: skip
    (11, "untrained-pick-head-pick", _untrained("pick", {"kind": "pick", "block": 0}, "/subtask")),
    (11, "untrained-place-head-trial", _untrained("place", {"seed": 1}, "/trial")),
]

CASES: list[tuple[int, str, Callable[[], dict]]] = [
    (b, name, fn if name in ("401-flood-log-rate", "log-file-rotates") else _quiet(fn))
    for b, name, fn in (*CASES_6, *CASES_7, *CASES_8, *CASES_10, *CASES_11)
]
