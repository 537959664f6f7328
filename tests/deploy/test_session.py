"""The daemon's session on the simulator backend, with toy ONNX ensembles."""

import threading
import time

import numpy as np
import pytest
from test_servo_onnx_policy import build_model, metadata

from deploy.daemon.session import SessionConfig, SubtaskRefused, build_session
from deploy.policy.preprocess import PreprocessConfig


def _args(model, **over):
    return SessionConfig(**{"model": str(model), "sim_seed": 3, **over})


def _model(tmp_path, bias):
    meta = metadata(
        members=4,
        input={
            "name": "image",
            "height": 150,
            "width": 150,
            "channels": 3,
            "dtype": "uint8",
            "layout": "NHWC",
        },
        preprocess=PreprocessConfig().to_dict(),
    )
    return build_model(tmp_path / "m.onnx", b=np.full(4, bias), meta=meta, size=150)


def test_pick_then_place_through_the_session(tmp_path):
    s = build_session(_args(_model(tmp_path, 5.0), instrument="ideal"))  # terminates at once
    ev = threading.Event()
    r = s.run_subtask(kind="pick", peg=None, block=0, abort=ev)
    assert r["status"] == "done" and r["success"] and r["correction"]["status"] == "terminated"
    with pytest.raises(SubtaskRefused, match="jaws hold block 0") as e:  # holding: no pick
        s.check_subtask(kind="pick", peg=None, block=1)
    assert e.value.status == 409
    r = s.run_subtask(kind="place", peg=6, block=None, abort=ev)
    assert r["success"]
    assert s.metrics()["counts"]["corrections"] == 2
    assert s.status()["backend"] == "sim"
    s.close()


def test_sim_pick_needs_a_block_id(tmp_path):
    s = build_session(_args(_model(tmp_path, 5.0)))
    with pytest.raises(SubtaskRefused, match="needs the block id") as e:
        s.check_subtask(kind="pick", peg=3, block=None)
    assert e.value.status == 422
    with pytest.raises(SubtaskRefused, match="pick first"):
        s.check_subtask(kind="place", peg=3, block=None)
    s.close()


def test_place_without_a_block_is_refused(tmp_path):
    s = build_session(_args(_model(tmp_path, 5.0)))
    try:
        s.run_subtask(kind="place", peg=6, block=None, abort=threading.Event())
    except ValueError as e:
        assert "pick first" in str(e)
    else:
        raise AssertionError("place without a held block must be refused")


def test_abort_stops_a_correction_within_a_tick(tmp_path):
    s = build_session(_args(_model(tmp_path, -5.0), realtime=True))  # never terminates
    ev = threading.Event()
    out = {}
    th = threading.Thread(
        target=lambda: out.update(s.run_subtask(kind="pick", peg=None, block=0, abort=ev))
    )
    th.start()
    deadline = time.monotonic() + 30
    while s.counts["corrections"] == 0 and s.servo is not None and time.monotonic() < deadline:
        if s.robot.is_busy() is False and s.clock.now() > 8.0:  # approach done, correcting
            break
        time.sleep(0.05)
    time.sleep(0.3)
    t_abort = time.monotonic()
    ev.set()
    th.join(timeout=5)
    assert not th.is_alive()
    assert time.monotonic() - t_abort < 0.5
    assert out["status"] == "aborted"
    pose = s.robot.commanded_pose()
    s.clock.inner.sleep_until(s.clock.now() + 1.0)
    assert s.robot.commanded_pose() == pose  # holding
