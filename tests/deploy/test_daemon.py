"""The daemon's HTTP/JSON API: routes, malformed requests, auth, busy, abort during a correction,
and a clean SIGTERM shutdown of a real process."""

from __future__ import annotations

import argparse
import http.client
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deploy.core.clock import WallClock
from deploy.core.interfaces import Frame, Pose
from deploy.daemon import (
    KIT_BLOCKS,
    KIT_PEGS,
    Daemon,
    DaemonConfigError,
    JsonFormatter,
    ServeConfig,
    add_serve_args,
    cmd_serve,
    parse_body,
    read_token,
    serve_config_from_args,
    session_config_from_args,
)
from deploy.daemon.session import SessionConfig, SubtaskRefused
from deploy.policy.onnx_policy import vote
from deploy.policy.servo import ServoConfig, run_correction

TOKEN = "s3cret-token-0123456789"


class RecordingRobot:
    """Jumps to each target; records the wall time of every move and hold."""

    def __init__(self) -> None:
        self.pose = Pose(40.0, 30.0, 0.0)
        self.lock = threading.Lock()
        self.moves: list[float] = []
        self.holds: list[float] = []

    def move_to(self, pose: Pose, speed: float | None = None) -> Pose:
        with self.lock:
            self.moves.append(time.monotonic())
            self.pose = pose
        return pose

    def hold(self) -> None:
        with self.lock:
            self.holds.append(time.monotonic())

    def commanded_pose(self) -> Pose:
        return self.pose


class CountingCamera:
    def __init__(self) -> None:
        self.seq = 0

    def read(self) -> Frame:
        self.seq += 1
        rgb = np.zeros((8, 8, 3), np.uint8)
        rgb.flat[:4] = np.frombuffer(self.seq.to_bytes(4, "little"), np.uint8)  # never identical
        return Frame(rgb, time.monotonic(), self.seq)

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return xy


class WanderingPolicy:
    """Never terminates: keeps the correction running until abort or timeout."""

    lambda_mm, rate_hz = 0.1, 10.0

    def query(self, crop: np.ndarray, subtask: str):
        return vote(np.tile([0.1, 0.0], (4, 1)), np.zeros(4), 0.7, 3)


class FakeSession:
    """Runs real corrections on a fake robot at ``rate_hz`` of wall time."""

    def __init__(self, rate_hz: float = 10.0, time_limit_s: float = 10.0) -> None:
        self.robot = RecordingRobot()
        self.rate_hz, self.time_limit_s = rate_hz, time_limit_s
        self.calls: list[tuple] = []
        self.aborts = 0
        self.closed = False
        self.log = logging.getLogger("fake_session")

    def run_subtask(self, *, kind: str, peg: int | None, block: int | None, abort) -> dict:
        self.calls.append(("subtask", kind, peg, block))
        if kind == "release":
            self.robot.hold()
            return {"status": "done"}
        res = run_correction(
            self.robot,
            CountingCamera(),
            WanderingPolicy(),
            lambda rgb, c: rgb,
            (0, 0),
            kind,
            clock=WallClock(),
            abort=abort,
            cfg=ServoConfig(rate_hz=self.rate_hz, time_limit_s=self.time_limit_s),
        )
        return res.to_dict()

    def run_trial(self, *, seed: int, abort) -> dict:
        self.calls.append(("trial", seed))
        if seed == 13:
            raise RuntimeError("unlucky seed")
        return {"seed": seed, "transfers": 12, "arr": np.arange(2)}  # not JSON-native on purpose

    def abort(self) -> None:
        self.aborts += 1

    def status(self) -> dict:
        pose = [self.robot.pose.x, self.robot.pose.y]
        return {"backend": "fake", "model": "none", "pose": pose, "last_error_mm": float("nan")}

    def metrics(self) -> dict:
        return {"corrections": sum(c[0] == "subtask" for c in self.calls)}

    def close(self) -> None:
        self.robot.hold()
        self.closed = True
        self.log.info("session closed, robot holding")


def request(
    daemon: Daemon,
    method: str,
    path: str,
    body: Any = None,
    headers: dict | None = None,
    raw: bytes | None = None,
) -> tuple[int, dict]:
    host, port = daemon.address
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    hdrs = {"Content-Type": "application/json"}
    if daemon.cfg.token:
        hdrs["Authorization"] = f"Bearer {daemon.cfg.token}"
    hdrs.update(headers or {})
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    conn.request(method, path, body=data, headers={k: v for k, v in hdrs.items() if v is not None})
    resp = conn.getresponse()
    payload = resp.read()
    conn.close()
    return resp.status, (json.loads(payload) if payload else {})


@pytest.fixture
def daemon():
    session = FakeSession()
    d = Daemon(ServeConfig(port=0), session).start()
    yield d
    d.close("test end")


def wait_for(cond, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


# --- read-only routes ----------------------------------------------------------------------


def test_health_status_metrics(daemon: Daemon) -> None:
    status, body = request(daemon, "GET", "/health")
    assert status == 200 and body["ok"] is True and body["busy"] is False
    status, body = request(daemon, "GET", "/status")
    assert status == 200 and body["session"]["backend"] == "fake"
    assert body["session"]["last_error_mm"] is None  # NaN becomes null, not a 500
    assert body["daemon"]["current"] is None
    status, body = request(daemon, "GET", "/metrics")
    assert status == 200 and body["daemon"]["responses"]["200"] >= 2
    assert body["session"] == {"corrections": 0}
    assert request(daemon, "GET", "/nope")[0] == 404
    assert request(daemon, "GET", "/trial")[0] == 405
    assert request(daemon, "POST", "/health", {})[0] == 405
    assert request(daemon, "DELETE", "/trial")[0] == 405
    assert request(daemon, "GET", "/jobs/99")[0] == 404


def test_trial_wait_returns_result(daemon: Daemon) -> None:
    status, job = request(daemon, "POST", "/trial", {"seed": 7, "wait": True})
    assert status == 200 and job["state"] == "done"
    assert job["result"]["seed"] == 7 and job["result"]["arr"] == "[0 1]"
    status, again = request(daemon, "GET", f"/jobs/{job['id']}")
    assert status == 200 and again["result"]["transfers"] == 12
    assert request(daemon, "GET", "/jobs")[1]["jobs"][-1]["id"] == job["id"]


def test_job_error_is_reported_and_daemon_survives(daemon: Daemon) -> None:
    status, job = request(daemon, "POST", "/trial", {"seed": 13, "wait": True})
    assert status == 200 and job["state"] == "error" and "unlucky seed" in job["error"]
    assert request(daemon, "GET", "/health")[0] == 200
    assert request(daemon, "GET", "/metrics")[1]["daemon"]["jobs"]["error"] == 1


# --- malformed requests never move the robot -------------------------------------------------


@pytest.mark.parametrize(
    ("path", "raw", "headers", "status", "message"),
    [
        ("/trial", b"{seed: 1}", None, 400, "malformed JSON"),
        ("/trial", b"\xff\xfe", None, 400, "malformed JSON"),
        ("/trial", b"[1, 2]", None, 400, "must be a JSON object"),
        ("/trial", b'{"seed": NaN}', None, 400, "NaN is not allowed"),
        ("/trial", b'{"seed": 1, "seed": 2}', None, 400, "duplicate field"),
        ("/trial", b"{}", None, 400, "'seed' is required"),
        ("/trial", b'{"seed": "1"}', None, 400, "must be an integer"),
        ("/trial", b'{"seed": true}', None, 400, "must be an integer"),
        ("/trial", b'{"seed": 1.0}', None, 400, "must be an integer"),
        ("/trial", b'{"seed": -1}', None, 422, "must be in 0.."),
        ("/trial", b'{"seed": 99999999999999999999}', None, 422, "must be in 0.."),
        ("/trial", b'{"seed": 1, "speed": 9}', None, 400, "unknown field"),
        ("/trial", b'{"seed": 1, "wait": "yes"}', None, 400, "true or false"),
        ("/subtask", b'{"kind": "push", "peg": 1}', None, 400, "'kind' must be"),
        ("/subtask", b'{"peg": 1}', None, 400, "'kind' must be"),
        ("/subtask", b'{"kind": "place"}', None, 400, "'peg' is required"),
        ("/subtask", b'{"kind": "pick"}', None, 400, "needs 'block' or 'peg'"),
        ("/subtask", b'{"kind": "place", "peg": 12}', None, 422, "'peg' must be in 0..11"),
        ("/subtask", b'{"kind": "pick", "block": 6}', None, 422, "'block' must be in 0..5"),
        ("/subtask", b'{"kind": "pick", "block": [1]}', None, 400, "must be an integer"),
        ("/abort", b'{"now": true}', None, 400, "unknown field"),
        ("/trial", b'{"seed": 1}', {"Content-Type": "text/plain"}, 415, "application/json"),
        ("/trial", b'{"seed": 1}', {"Content-Length": "abc"}, 400, "Content-Length"),
        ("/trial", b"x" * 20000, None, 413, "body over"),
    ],
)
def test_malformed_requests_are_4xx_and_never_move(
    daemon: Daemon, path: str, raw: bytes, headers, status: int, message: str
) -> None:
    got, body = request(daemon, "POST", path, raw=raw, headers=headers)
    assert got == status and message in body["error"]
    session = daemon.session
    assert session.calls == [] and session.robot.moves == []  # type: ignore[attr-defined]
    assert request(daemon, "GET", "/health")[0] == 200


def test_chunked_body_refused(daemon: Daemon) -> None:
    host, port = daemon.address
    conn = http.client.HTTPConnection(host, port, timeout=5)
    conn.putrequest("POST", "/trial")
    conn.putheader("Content-Type", "application/json")
    conn.putheader("Transfer-Encoding", "chunked")
    conn.endheaders()
    conn.send(b'a\r\n{"seed": 1}\r\n0\r\n\r\n')
    resp = conn.getresponse()
    assert resp.status == 411
    conn.close()
    assert daemon.session.calls == []  # type: ignore[attr-defined]


def test_parse_body_empty_is_empty_object() -> None:
    assert parse_body(b"") == {} and parse_body(b"  \n") == {}


# --- auth and binding ---------------------------------------------------------------------


def test_refuses_to_bind_beyond_loopback_without_token() -> None:
    with pytest.raises(DaemonConfigError, match="without a token"):
        Daemon(ServeConfig(host="0.0.0.0", port=0), FakeSession())
    with pytest.raises(ValueError, match="at least 16"):
        ServeConfig(token="short")


def test_token_required_when_set() -> None:
    d = Daemon(ServeConfig(host="0.0.0.0", port=0, token=TOKEN), FakeSession()).start()
    try:
        assert request(d, "GET", "/health")[0] == 200
        status, body = request(d, "GET", "/health", headers={"Authorization": None})
        assert status == 401 and "bearer token" in body["error"]
        status, _ = request(
            d,
            "POST",
            "/trial",
            {"seed": 1},
            headers={"Authorization": "Bearer wrong-token-0123456"},
        )
        assert status == 401 and d.session.calls == []  # type: ignore[attr-defined]
    finally:
        d.close()


def test_foreign_host_header_refused_on_loopback(daemon: Daemon) -> None:
    status, body = request(
        daemon, "POST", "/trial", {"seed": 1}, headers={"Host": "evil.example:8765"}
    )
    assert status == 403 and daemon.session.calls == []  # type: ignore[attr-defined]
    assert request(daemon, "GET", "/health", headers={"Host": "localhost:8765"})[0] == 200


# --- serialised motion and abort ------------------------------------------------------------


def test_busy_then_abort_during_a_correction(daemon: Daemon) -> None:
    session: FakeSession = daemon.session  # type: ignore[assignment]
    status, job = request(daemon, "POST", "/subtask", {"kind": "pick", "block": 2})
    assert status == 202 and job["state"] == "running"
    assert session.calls == [("subtask", "pick", None, 2)]
    wait_for(lambda: len(session.robot.moves) >= 2)  # the correction is under way
    assert request(daemon, "POST", "/trial", {"seed": 1})[0] == 409  # one motion at a time
    assert request(daemon, "POST", "/subtask", {"kind": "place", "peg": 3})[0] == 409
    assert request(daemon, "GET", "/status")[1]["daemon"]["busy"] is True

    t_abort = time.monotonic()
    status, body = request(daemon, "POST", "/abort")
    answered = time.monotonic() - t_abort
    assert status == 200 and body == {"aborted": True, "job": job["id"]}
    assert answered < 0.5  # answered at once, not after the job
    n_moves = len(session.robot.moves)
    wait_for(lambda: not request(daemon, "GET", "/health")[1]["busy"], timeout=2.0)
    stopped = time.monotonic() - t_abort
    period = 1.0 / session.rate_hz
    assert stopped < period + 0.15  # motion stopped within one control tick (plus slack)
    assert len(session.robot.moves) <= n_moves  # no command after the abort was answered
    assert session.robot.holds and session.robot.holds[-1] >= t_abort
    final = request(daemon, "GET", f"/jobs/{job['id']}")[1]
    assert final["aborted"] is True and final["result"]["outcome"] == "aborted"
    assert session.aborts == 1
    # idle abort is harmless; the next job runs normally
    assert request(daemon, "POST", "/abort", {})[1] == {"aborted": False, "job": None}
    assert request(daemon, "POST", "/trial", {"seed": 2, "wait": True})[1]["state"] == "done"


def test_abort_before_the_worker_starts_is_not_lost() -> None:
    session = FakeSession()
    d = Daemon(ServeConfig(port=0), session)  # no HTTP needed
    job = d.submit("subtask", {"kind": "pick", "peg": 0, "block": None})
    d.abort()  # may well land before the correction's first tick
    assert job.done.wait(2.0)
    assert job.result["outcome"] == "aborted"
    d.close()


def test_close_aborts_the_running_job_and_closes_the_session() -> None:
    session = FakeSession()
    d = Daemon(ServeConfig(port=0), session).start()
    request(d, "POST", "/subtask", {"kind": "place", "peg": 7})
    wait_for(lambda: len(session.robot.moves) >= 1)
    d.close("test")
    assert session.closed and session.aborts == 1
    assert d.jobs()[-1]["result"]["outcome"] == "aborted"


# --- the process: JSON logs and SIGTERM --------------------------------------------------------


def test_sigterm_shuts_down_cleanly_with_robot_holding(tmp_path: Path) -> None:
    script = tmp_path / "serve_fake.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import sys
            sys.path.insert(0, {str(Path(__file__).parent)!r})
            from test_daemon import FakeSession
            from deploy.daemon import ServeConfig, serve
            sys.exit(serve(ServeConfig(port=0), FakeSession()))
            """
        )
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen(
        [sys.executable, str(script)], stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        port = None
        lines = []
        deadline = time.monotonic() + 20
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            rec = json.loads(line)
            if rec["msg"] == "listening":
                port = rec["port"]
        assert port, "".join(lines)
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        conn.request(
            "POST",
            "/subtask",
            body=b'{"kind": "pick", "block": 1}',
            headers={"Content-Type": "application/json"},
        )
        assert conn.getresponse().status == 202
        conn.close()
        time.sleep(0.25)  # let the correction run a couple of ticks
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=10)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    records = [json.loads(x) for x in (lines + out.splitlines()) if x.strip()]
    msgs = [r["msg"] for r in records]
    assert "signal" in msgs and "shutting down" in msgs
    end = next(r for r in records if r["msg"] == "job end")
    assert end["aborted"] is True
    assert msgs.index("session closed, robot holding") < msgs.index(
        "shutdown complete; robot left holding"
    )
    assert all({"ts", "level", "logger", "msg"} <= set(r) for r in records)


def test_json_formatter() -> None:
    rec = logging.LogRecord("x", logging.INFO, __file__, 1, "hello %s", ("you",), None)
    rec.fields = {"job": 3}
    d = json.loads(JsonFormatter().format(rec))
    assert d["msg"] == "hello you" and d["job"] == 3 and d["level"] == "INFO"


def test_cli_args(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ap = argparse.ArgumentParser(prog="ivs-deploy")
    add_serve_args(ap.add_subparsers(dest="cmd", required=True))  # as deploy/cli.py does
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    args = ap.parse_args(
        [
            "serve",
            "--model",
            "m.onnx",
            "--backend",
            "dvrk",
            "--host",
            "0.0.0.0",
            "--port",
            "9000",
            "--token-file",
            str(token_file),
            "--arm",
            "PSM2",
        ]
    )
    assert args.func is cmd_serve and args.backend == "dvrk" and args.arm == "PSM2"
    cfg = serve_config_from_args(args)
    assert (cfg.host, cfg.port, cfg.token, cfg.log_json) == ("0.0.0.0", 9000, TOKEN, True)
    monkeypatch.setenv("IVS_DEPLOY_TOKEN", "from-the-environment-123")
    cfg = serve_config_from_args(ap.parse_args(["serve", "--model", "m", "--plain-logs"]))
    assert cfg.token == "from-the-environment-123" and cfg.log_json is False
    empty = tmp_path / "empty"
    empty.write_text("")
    with pytest.raises(DaemonConfigError, match="empty"):
        serve_config_from_args(ap.parse_args(["serve", "--model", "m", "--token-file", str(empty)]))
    with pytest.raises(SystemExit):  # --model is required
        ap.parse_args(["serve"])


def test_cmd_serve_builds_session_then_serves(monkeypatch: pytest.MonkeyPatch) -> None:
    import deploy.daemon.args as args_mod

    built, served = [], []
    parser = add_serve_args(
        argparse.ArgumentParser(), session_factory=lambda c: built.append(c) or FakeSession()
    )

    def fake_serve(cfg, *, build, install_logging):
        served.append((cfg, build()))
        return 0

    monkeypatch.setattr(args_mod, "serve", fake_serve)
    monkeypatch.delenv("IVS_DEPLOY_TOKEN", raising=False)
    args = parser.parse_args(["--model", "m.onnx", "--port", "0", "--sim-seed", "4"])
    assert cmd_serve(args) == 0 and len(built) == 1 and served[0][0].port == 0
    cfg = built[0]
    assert isinstance(cfg, SessionConfig) and (cfg.model, cfg.sim_seed) == ("m.onnx", 4)
    assert cfg.hardware is None  # the sim backend needs no dVRK hardware config
    args = parser.parse_args(["--model", "m.onnx", "--backend", "dvrk", "--arm", "PSM2"])
    assert cmd_serve(args) == 0
    hw = built[-1].hardware
    assert (hw.arm, hw.camera) == ("PSM2", "opencv:0")  # a HardwareConfig, not a Namespace
    # a bad bind is a usage error: refused before the session (model, robot) is built
    args = parser.parse_args(["--model", "m.onnx", "--host", "0.0.0.0"])
    assert cmd_serve(args) == 2
    assert len(built) == 2  # the refused bind built nothing


# --- hardening: kit ids, session refusals, bind before load, token mode, CLI convention --------


def test_kit_ids_agree_with_the_simulator() -> None:
    from sim2d.geometry import N_BLOCKS, N_PEGS

    assert (KIT_PEGS, KIT_BLOCKS) == (N_PEGS, N_BLOCKS) == (12, 6)


class RefusingSession(FakeSession):
    """Holds a block: a pick is refused (409); a pick without block is never possible (422)."""

    def check_subtask(self, *, kind: str, peg, block) -> None:
        if kind == "pick" and block is None:
            raise SubtaskRefused("on the simulator a pick needs the block id 'block'", 422)
        if kind == "pick":
            raise SubtaskRefused("the jaws hold block 2: place it before the next pick")


def test_session_refusals_are_4xx_and_never_move() -> None:
    d = Daemon(ServeConfig(port=0), RefusingSession()).start()
    try:
        status, body = request(d, "POST", "/subtask", {"kind": "pick", "block": 1})
        assert status == 409 and "jaws hold block 2" in body["error"]
        status, body = request(d, "POST", "/subtask", {"kind": "pick", "peg": 3})
        assert status == 422 and "needs the block id" in body["error"]
        assert d.session.calls == []  # type: ignore[union-attr]
        assert request(d, "POST", "/subtask", {"kind": "place", "peg": 3})[0] == 202
    finally:
        d.close()


def test_health_and_abort_answer_while_the_session_loads() -> None:
    d = Daemon(ServeConfig(port=0)).start()  # bound and serving, no session yet
    try:
        status, body = request(d, "GET", "/health")
        assert status == 200 and body["ready"] is False
        assert request(d, "POST", "/abort", {}) == (200, {"aborted": False, "job": None})
        status, body = request(d, "POST", "/trial", {"seed": 1})
        assert status == 503 and "loading" in body["error"]
        assert request(d, "GET", "/status")[1]["session"] is None
        session = FakeSession()
        d.attach(session)
        assert request(d, "GET", "/health")[1]["ready"] is True
        assert request(d, "POST", "/trial", {"seed": 1, "wait": True})[0] == 200
        assert session.calls == [("trial", 1)]
    finally:
        d.close()


def test_taken_port_fails_fast_with_one_line(assets_dir: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
        env.pop("IVS_DEPLOY_TOKEN", None)
        t = time.monotonic()
        proc = subprocess.run(
            [sys.executable, "-m", "deploy.cli", "serve", "--port", str(port), "--model",
             str(assets_dir / "regress_A_k4.onnx")],
            capture_output=True, text=True, env=env, timeout=30,
        )  # fmt: skip
        elapsed = time.monotonic() - t
        # what starting the interpreter and importing the CLI costs on this machine right now
        t = time.monotonic()
        subprocess.run([sys.executable, "-c", "import deploy.cli"], env=env, check=True)
        startup = time.monotonic() - t
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert f"cannot listen on 127.0.0.1:{port}" in lines[0] and "in use" in lines[0]
    assert elapsed < startup + 1.0, (elapsed, startup)  # the model is never loaded
    assert "loaded" not in proc.stderr


def test_model_refused_is_one_line_exit_1(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "serve", "--port", "0", "--model", str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=30,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("ivs-deploy: error: ") and "is a directory" in last
    assert "Traceback" not in proc.stderr


def test_world_readable_token_file_warns(tmp_path: Path, caplog) -> None:
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN)
    token_file.chmod(0o644)
    with caplog.at_level(logging.WARNING):
        assert read_token(str(token_file)) == TOKEN
    assert "readable by group/others" in caplog.text
    caplog.clear()
    token_file.chmod(0o600)
    with caplog.at_level(logging.WARNING):
        read_token(str(token_file))
    assert "readable" not in caplog.text


def test_serve_cli_convention(capsys) -> None:
    ap = argparse.ArgumentParser(prog="ivs-deploy")
    add_serve_args(ap.add_subparsers(dest="cmd", required=True))
    with pytest.raises(SystemExit) as e:  # the id ranges are the kit's, not a flag
        ap.parse_args(["serve", "--model", "m", "--n-pegs", "40"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        ap.parse_args(["serve", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 8765)" in text and "(default: 127.0.0.1)" in text
    parser = add_serve_args(argparse.ArgumentParser())
    for action in parser._actions:
        if action.dest != "help":
            assert action.help, f"--{action.dest} has no help"


def test_on_uncertain_holds_on_the_dvrk_by_default_as_help_says(capsys) -> None:
    from deploy.daemon.session import daemon_servo_config

    parser = add_serve_args(argparse.ArgumentParser())
    resolved = {}
    for backend in ("sim", "dvrk"):
        args = parser.parse_args(["--model", "m", "--backend", backend])
        resolved[backend] = session_config_from_args(args).servo_config().on_uncertain
        assert resolved[backend] == daemon_servo_config(backend).on_uncertain
    assert resolved == {"sim": "report", "dvrk": "hold"}  # the simulator keeps its default
    for choice in ("hold", "report", "ignore"):
        args = parser.parse_args(["--model", "m", "--backend", "dvrk", "--on-uncertain", choice])
        assert session_config_from_args(args).servo_config().on_uncertain == choice
    with pytest.raises(SystemExit):
        parser.parse_args(["--model", "m", "--on-uncertain", "panic"])
    capsys.readouterr()
    with pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"None: {resolved['dvrk']} on the dVRK, {resolved['sim']} in sim" in text


def test_release_is_validated_like_the_other_subtasks(daemon: Daemon) -> None:
    for body in ({"kind": "release", "peg": 3}, {"kind": "release", "block": 1}):
        status, reply = request(daemon, "POST", "/subtask", body)
        assert status == 400 and "release takes no" in reply["error"]
    status, job = request(daemon, "POST", "/subtask", {"kind": "release", "wait": True})
    assert status == 200 and job["params"] == {"kind": "release", "peg": None, "block": None}


@pytest.mark.parametrize("kind", ["fifo", "dir", "devzero", "missing"])
def test_a_token_file_that_is_not_a_regular_file_is_refused_at_once(
    tmp_path: Path, kind: str
) -> None:
    path = Path("/dev/zero") if kind == "devzero" else tmp_path / "token"
    if kind == "fifo":
        os.mkfifo(path)  # a plain open() blocks here until a writer appears
    elif kind == "dir":
        path.mkdir()
    out: list[BaseException] = []

    def read() -> None:
        try:
            read_token(str(path))
        except BaseException as e:
            out.append(e)

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(2.0)
    if t.is_alive():  # unblock the reader (a writer opens the FIFO), then fail
        os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail(f"reading a {kind} token file blocked")
    assert out and isinstance(out[0], DaemonConfigError), out
    message = str(out[0])
    assert str(path) in message and "\n" not in message
    if kind != "missing":
        assert "not a regular file" in message
