"""The session's belief of what the jaws hold follows what happened (docs/DEPLOY.md, "The
session contract"): a trial resets it with the world, a pick or place stopped after the jaws
moved leaves it unknown, and an unknown belief refuses every move that depends on it until the
operator releases the jaws. The simulator's judge is the ground truth the belief is held to."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import pytest
from test_session import _model

from deploy.daemon.session import RobotSession, SubtaskRefused, daemon_servo_config
from deploy.policy.onnx_policy import OnnxEnsemble
from deploy.rig.sim import SimSession


class Spy:
    """Wraps the backend's robot: records the jaw commands that reach it, and can set an abort event when a
    chosen command is issued (so an abort lands at an exact point of a coarse motion)."""

    def __init__(self, robot) -> None:
        self._robot = robot
        self.jaw_commands: list[bool] = []
        self.trigger: tuple[str, object] | None = None  # (method, argument)
        self.event: threading.Event | None = None

    def __getattr__(self, name):
        return getattr(self._robot, name)

    def _maybe_trigger(self, name: str, arg: object) -> None:
        if self.trigger == (name, arg) and self.event is not None:
            self.event.set()
            self.trigger = None

    def set_jaw(self, open: bool) -> None:
        self.jaw_commands.append(bool(open))
        self._robot.set_jaw(open)
        self._maybe_trigger("set_jaw", bool(open))

    def set_height(self, down: bool) -> None:
        self._robot.set_height(down)
        self._maybe_trigger("set_height", bool(down))


class FailingCamera:
    """The session's camera, made to fail every read while ``failing`` is set."""

    def __init__(self, camera) -> None:
        self._camera = camera
        self.failing = False

    def __getattr__(self, name):
        return getattr(self._camera, name)

    def read(self):
        if self.failing:
            raise OSError("camera unplugged")
        return self._camera.read()


def spied_session(model, wrap):
    """The simulator session ``build_session`` makes, its backend robot wrapped by ``wrap``
    before the session sees it: the wrapper sees every command that reaches the arm."""
    sim = SimSession.make("ideal", 3, render=True)
    robot = wrap(sim.robot)
    s = RobotSession(
        "sim",
        robot,
        sim.camera,
        sim.clock,
        OnnxEnsemble(str(model)),
        perceive=sim.perceive,
        referee=sim.referee,
        world=sim.world,
        servo_cfg=daemon_servo_config("sim"),
    )
    return s, robot


@pytest.fixture
def spied(tmp_path):
    s, spy = spied_session(_model(tmp_path, 5.0), Spy)  # terminates at once
    yield s, spy
    s.close()


@pytest.fixture
def session(spied):
    return spied[0]


@pytest.fixture
def spy(spied):
    return spied[1]


def _judge(s):
    return s.world.judge


def test_a_trial_resets_the_belief_with_the_world(session) -> None:
    ev = threading.Event()
    assert session.run_subtask(kind="pick", peg=None, block=0, abort=ev)["success"]
    assert _judge(session).held_block() == 0
    out = session.run_trial(seed=1, abort=ev)
    assert out["status"] == "done"
    assert _judge(session).held_block() is None  # the world was reset: the jaws are empty
    session.check_subtask(kind="pick", peg=None, block=1)  # so a pick is allowed ...
    with pytest.raises(SubtaskRefused, match="pick first"):  # ... and a place is not
        session.check_subtask(kind="place", peg=6, block=None)
    assert session.status()["jaws"]["belief"] == "empty"


def test_an_abort_during_the_lift_leaves_the_belief_unknown(session, spy) -> None:
    ev = threading.Event()
    spy.trigger, spy.event = ("set_height", False), ev  # the lift after the jaws closed
    spy.jaw_commands.clear()
    out = session.run_subtask(kind="pick", peg=None, block=0, abort=ev)
    assert out["status"] == "aborted"
    assert _judge(session).held_block() == 0  # the block is in the jaws
    jaws = session.status()["jaws"]
    assert jaws["belief"] == "unknown" and "release" in jaws["why"]
    for kind, peg, block in (("pick", None, 1), ("place", 6, None)):
        with pytest.raises(SubtaskRefused, match="unknown") as e:
            session.check_subtask(kind=kind, peg=peg, block=block)
        assert e.value.status == 409
    with pytest.raises(ValueError, match="unknown"):  # the job itself refuses too
        session.run_subtask(kind="pick", peg=None, block=1, abort=threading.Event())
    assert spy.jaw_commands == [False]  # nothing opened the jaws: block 0 was not dropped
    assert _judge(session).held_block() == 0
    # the operator's release opens the jaws where the tool is; then the session knows again
    session.check_subtask(kind="release", peg=None, block=None)
    out = session.run_subtask(kind="release", peg=None, block=None, abort=threading.Event())
    assert out["status"] == "done" and spy.jaw_commands[-1] is True
    assert _judge(session).held_block() is None
    assert session.status()["jaws"]["belief"] == "empty"
    session.check_subtask(kind="pick", peg=None, block=1)


def test_an_abort_before_the_jaws_close_leaves_them_empty(session, spy) -> None:
    ev = threading.Event()
    spy.trigger, spy.event = ("set_height", True), ev  # the descent, before the jaws close
    out = session.run_subtask(kind="pick", peg=None, block=0, abort=ev)
    assert out["status"] == "aborted" and _judge(session).held_block() is None
    assert session.status()["jaws"]["belief"] == "empty"
    session.check_subtask(kind="pick", peg=None, block=1)


def test_an_aborted_place_leaves_the_belief_unknown(session) -> None:
    assert session.run_subtask(kind="pick", peg=None, block=0, abort=threading.Event())["success"]
    ev = threading.Event()
    ev.set()  # an abort that lands before the place's first tick
    out = session.run_subtask(kind="place", peg=6, block=None, abort=ev)
    assert out["status"] == "aborted"
    assert session.status()["jaws"]["belief"] == "unknown"
    with pytest.raises(SubtaskRefused, match="unknown"):
        session.check_subtask(kind="pick", peg=None, block=1)


def test_a_place_that_holds_on_a_fault_keeps_the_block(session) -> None:
    ev = threading.Event()
    assert session.run_subtask(kind="pick", peg=None, block=0, abort=ev)["success"]
    camera = FailingCamera(session.camera)
    session.camera = camera
    camera.failing = True  # the place's correction faults: the block stays in the jaws
    out = session.run_subtask(kind="place", peg=6, block=None, abort=ev)
    camera.failing = False
    assert out["success"] is False and out["correction"]["status"] == "fault"
    assert _judge(session).held_block() == 0
    with pytest.raises(SubtaskRefused, match="jaws hold block 0"):  # a pick would drop it
        session.check_subtask(kind="pick", peg=None, block=1)
    assert session.status()["jaws"] == {"belief": "holding", "block": 0, "why": None}
    out = session.run_subtask(kind="place", peg=6, block=None, abort=ev)  # and it can be placed
    assert out["success"] is True and _judge(session).held_block() is None


def test_a_trial_is_refused_when_the_jaws_are_unknown_off_the_simulator(session, spy) -> None:
    ev = threading.Event()
    spy.trigger, spy.event = ("set_height", False), ev
    session.run_subtask(kind="pick", peg=None, block=0, abort=ev)
    session.world = None  # as on the dVRK: a trial cannot reset what the jaws hold
    with pytest.raises(SubtaskRefused, match="unknown") as e:
        session.check_trial(seed=1)
    assert e.value.status == 409


def test_untrained_heads_are_refused_before_anything_moves(session) -> None:
    session.policy = SimpleNamespace(untrained_heads=frozenset({"place"}))
    session.check_subtask(kind="pick", peg=None, block=0)
    with pytest.raises(SubtaskRefused, match="place.*never trained") as e:
        session.check_subtask(kind="place", peg=6, block=None)
    assert e.value.status == 409
    with pytest.raises(SubtaskRefused, match="place.*never trained"):
        session.check_trial(seed=1)
