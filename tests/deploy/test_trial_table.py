"""What a correction's outcome permits next: the trial runner's one table (deploy/trials/trial.py),
row by row, and on the simulator: no grasp or drop after a correction that should stop, and a
trial that stops where it is."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deploy.core.interfaces import Frame
from deploy.policy.coarse import CoarsePolicy
from deploy.rig.sim import SimSession
from deploy.trials.trial import (
    COMPLETE,
    COMPLETES_AFTER,
    HOLD,
    NEXT_AFTER,
    STOP,
    TrialResult,
    next_step,
    run_trial,
)

MODEL = Path(__file__).resolve().parents[1] / "assets" / "regress_A_k4.onnx"


def flagged(status: str, n: int, of: int | None) -> dict:
    d = {"status": status, "uncertain": n > 0, "uncertain_count": n}
    return d if of is None else d | {"queries": of}


@pytest.mark.parametrize(
    "corr,verdict",
    [
        (None, COMPLETE),  # no correction ran (UNCAL, CAL)
        ({"status": "terminated"}, COMPLETE),
        ({"status": "timeout"}, COMPLETE),
        ({"status": "settled"}, COMPLETE),
        (flagged("timeout", 0, 120), COMPLETE),
        (flagged("timeout", 60, 120), COMPLETE),  # half: not dominated
        (flagged("settled", 12, 49), COMPLETE),
        (flagged("terminated", 1, 2), COMPLETE),
        (flagged("timeout", 61, 120), STOP),
        (flagged("timeout", 120, 120), STOP),  # a swapped-channel camera's pick
        (flagged("timeout", 119, 120), STOP),  # one unflagged tick does not let it grasp
        # converged by itself: completes however flagged (a development seed's settled place
        # with 37 of 37 flagged seated its block)
        (flagged("settled", 37, 37), COMPLETE),
        (flagged("terminated", 1, 1), COMPLETE),
        (flagged("timeout", 5, None), STOP),  # flagged, and nothing to weigh it against
        (flagged("settled", 5, None), STOP),
        (flagged("timeout", 5, 3), STOP),
        (flagged("terminated", 5, 0), STOP),
        ({"status": "timeout", "uncertain_count": "many", "queries": 10}, STOP),
        ({"status": "timeout", "uncertain_count": float("nan"), "queries": 10}, STOP),
        ({"status": "uncertain"}, HOLD),
        ({"status": "fault", "error": "the camera's frame format changed"}, STOP),
        ({"status": "aborted"}, STOP),
        ({"status": "something new"}, STOP),
        ({"status": None}, STOP),
        ({}, STOP),
        ("terminated", STOP),  # not a summary at all
    ],
)
def test_the_outcome_table(corr, verdict) -> None:
    got, why = next_step(corr)
    assert got == verdict
    assert (why is None) == (verdict == COMPLETE)
    if isinstance(corr, dict) and corr.get("error"):
        assert corr["error"] in why


def test_the_table_covers_every_servo_outcome() -> None:
    from deploy.policy.servo import OUTCOMES

    assert set(NEXT_AFTER) == set(OUTCOMES)
    assert COMPLETES_AFTER == ("terminated", "timeout", "settled")


# --- on the simulator ------------------------------------------------------------------------


class Spy:
    """Records the grasp and drop motions (height and jaw commands) the runner sends."""

    def __init__(self, robot) -> None:
        self.calls: list[tuple[str, bool]] = []
        for name in ("set_height", "set_jaw"):
            inner = getattr(robot, name)
            setattr(robot, name, self._wrap(name, inner))

    def _wrap(self, name, inner):
        def call(flag: bool) -> None:
            self.calls.append((name, bool(flag)))
            return inner(flag)

        return call


def trial(corrector, seed: int = 4, session: SimSession | None = None):
    s = session or SimSession.make("ideal", seed, render=False)
    spy = Spy(s.robot)
    coarse = CoarsePolicy(s.robot, s.clock)
    return run_trial(coarse, s.clock, s.perceive, s.referee, seed, corrector), s, spy


def scripted(script: dict, default: dict | None = None):
    """A corrector answering ``script[(kind, n)]`` for the n-th correction of that kind."""
    seen = {"pick": 0, "place": 0}

    def corrector(kind: str, peg: int, xy: np.ndarray) -> dict:
        n = seen[kind]
        seen[kind] += 1
        return dict(script.get((kind, n), default or {"status": "terminated"}))

    return corrector


def test_an_uncertain_dominated_timeout_neither_grasps_nor_goes_on() -> None:
    res, s, spy = trial(scripted({("pick", 0): flagged("timeout", 120, 120)}))
    assert len(res.transfers) == 1 and not res.transfers[0].pick_ok
    assert res.stopped and "120 of its 120 queries" in res.stopped
    assert ("set_height", True) not in spy.calls  # never descended to grasp
    assert s.world.judge.held_block() is None
    assert res.transfers[0].subtasks[0].verdict == STOP


def test_a_place_that_settled_by_itself_drops_however_flagged() -> None:
    res, s, spy = trial(scripted({("place", 0): flagged("settled", 37, 37)}))
    assert res.stopped is None and res.transfers[0].place_ok  # seated, as the paper's loop
    assert res.transfers[0].subtasks[1].verdict == COMPLETE


def test_a_fault_during_a_place_stops_the_trial_with_the_block_still_held() -> None:
    error = "the camera's frame format changed: (4, 4, 3) uint8, not (544, 832, 3) uint8"
    res, s, spy = trial(scripted({("place", 0): {"status": "fault", "error": error}}))
    assert len(res.transfers) == 1 and res.transfers[0].pick_ok
    assert res.transfers[0].place_ok is False
    assert res.stopped and "'fault'" in res.stopped and error in res.stopped
    assert s.world.judge.held_block() == 0  # not dropped, not carried to the next block
    after = spy.calls[spy.calls.index(("set_jaw", False)) + 1 :]  # after the grasp closed
    assert ("set_jaw", True) not in after  # the jaws never opened again


def test_an_uncertain_place_stops_the_trial_rather_than_open_the_jaws_elsewhere() -> None:
    res, s, spy = trial(scripted({("place", 0): {"status": "uncertain"}}))
    assert len(res.transfers) == 1 and res.stopped and "still in the jaws" in res.stopped
    assert s.world.judge.held_block() == 0
    assert res.transfers[0].subtasks[1].verdict == HOLD


def test_an_uncertain_pick_holds_and_the_trial_goes_on() -> None:
    res, s, _ = trial(scripted({("pick", 0): {"status": "uncertain"}}))
    assert res.stopped is None and not res.transfers[0].pick_ok
    assert res.transfers[0].subtasks[0].verdict == HOLD
    assert len(res.transfers) == 6 + 5 and all(t.success for t in res.transfers[1:])


def test_a_trial_stopped_by_a_correction_keeps_its_reason_through_json() -> None:
    res, _, _ = trial(scripted({("pick", 1): {"status": "aborted"}}))
    assert res.stopped and "'aborted'" in res.stopped and len(res.transfers) == 2
    back = TrialResult.from_dict(res.to_dict())
    assert back.stopped == res.stopped
    assert [s.verdict for t in back.transfers for s in t.subtasks] == [COMPLETE, COMPLETE, STOP]


class SwappedChannels:
    """The simulator's camera turned BGR after start-up: the right shape, the wrong picture."""

    def __init__(self, inner) -> None:
        self.inner, self.swapped = inner, False

    def read(self) -> Frame:
        f = self.inner.read()
        rgb = np.ascontiguousarray(f.rgb[..., ::-1]) if self.swapped else f.rgb
        return Frame(rgb, f.t, f.seq)

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return self.inner.world_to_pixel(xy)


def test_a_camera_that_swaps_its_channels_never_grasps() -> None:
    pytest.importorskip("onnxruntime")
    from deploy.trials.config import EvalConfig
    from deploy.trials.correctors import make_ivs_corrector

    s = SimSession.make("B", 4242, render=True)
    cam = s.camera = SwappedChannels(s.camera)
    cfg = EvalConfig(policy="ivs", model=str(MODEL), extra={"time_limit_s": 1.0})
    corrector = make_ivs_corrector(cfg, s)  # checks the frame shape at start-up, as eval does
    cam.swapped = True
    res, s, spy = trial(corrector, 4242, s)
    assert ("set_height", True) not in spy.calls and s.world.judge.held_block() is None
    assert res.stopped and len(res.transfers) == 1
    corr = res.transfers[0].subtasks[0].correction
    assert corr["status"] == "timeout" and corr["queries"] == 10
    assert corr["uncertain_count"] == 10  # the safety signal sees every swapped crop
