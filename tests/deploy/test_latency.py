"""Capture-to-command latency: every corrective move records how old its frame was, on the loop
clock, and the figure reaches the correction's result, eval's summary and the daemon's metrics."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import pytest
from test_servo import PointRobot, const_policy
from test_servo_safety import LiveCamera, run

from deploy.core.clock import FakeClock
from deploy.core.timing import CycleTimer
from deploy.trials.eval import EvalConfig, evaluate

ASSETS = Path(__file__).resolve().parents[1] / "assets"


def test_the_timer_keeps_latencies_apart_and_drops_what_is_not_one() -> None:
    t = CycleTimer()
    for v in (0.010, 0.020, 0.030, math.nan, -0.001, math.inf):
        t.add_latency(v)
    assert t.latency_samples() == [0.010, 0.020, 0.030]
    other = CycleTimer()
    other.add_latency(0.040)
    t.merge(other)
    s = t.summary()["capture_to_command"]
    assert s["n"] == 4 and s["p50_ms"] == pytest.approx(25.0) and s["max_ms"] == pytest.approx(40.0)
    assert t.summary()["sections"]["command"]["n"] == 0  # wall-time sections are untouched
    assert CycleTimer().summary()["capture_to_command"]["n"] == 0


@pytest.mark.parametrize("age_s", [0.0, 0.04, 0.09])
def test_each_move_records_the_age_of_its_frame(age_s: float) -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    cam = LiveCamera(clock, stamp=lambda i, c: (i + 1, c.now() - age_s))
    res = run(robot, cam, const_policy([1.0, 0.0]), clock, time_limit_s=1.0)
    lat = res.timing["capture_to_command"]
    assert res.updates > 5 and lat["n"] == res.updates
    assert lat["p50_ms"] == pytest.approx(age_s * 1e3, abs=1e-6)
    assert lat["max_ms"] == pytest.approx(age_s * 1e3, abs=1e-6)


def test_holds_and_refused_frames_record_no_latency() -> None:
    clock = FakeClock(100.0)
    robot = PointRobot(clock)
    cam = LiveCamera(clock, stamp=lambda i, c: (i + 1, math.nan))  # every frame stale
    res = run(robot, cam, const_policy([1.0, 0.0]), clock, time_limit_s=1.0)
    assert res.updates == 0 and res.timing["capture_to_command"]["n"] == 0


def test_eval_reports_the_latency_of_every_correction() -> None:
    side = json.loads((ASSETS / "regress_A_k4.json").read_text())
    summary, trials = evaluate(
        EvalConfig(
            policy="ivs", model=str(ASSETS / "regress_A_k4.onnx"), instrument="A", trials=1,
            seed=90500, extra={"omega": side["omega"], "kappa": side["kappa"]},
        ),
        progress=False,
    )  # fmt: skip
    rows = [s.correction for t in trials for tr in t.transfers for s in tr.subtasks]
    rows = [c for c in rows if c]
    assert rows and all({"latency_p50_ms", "latency_p99_ms", "latency_n"} <= set(c) for c in rows)
    lat = summary["capture_to_command"]
    assert lat["commands"] == sum(c["latency_n"] for c in rows) > 0
    # sim2d's camera delivers the newest of camera_fps frames a second: never older than a period
    assert 0.0 <= lat["p50_ms"] <= lat["worst_p99_ms"] <= lat["max_ms"] <= 1e3 / 30.0 + 1e-6


def test_the_daemons_metrics_carry_the_sessions_latency() -> None:
    from deploy.daemon.session import SessionConfig, build_session

    s = build_session(
        SessionConfig(model=str(ASSETS / "regress_A_k4.onnx"), sim_seed=90501, instrument="A")
    )
    try:
        r = s.run_subtask(kind="pick", peg=None, block=0, abort=threading.Event())
        lat = s.metrics()["timing"]["capture_to_command"]
        assert lat["n"] == r["correction"]["updates"] > 0, (lat, r["correction"])
        assert 0.0 <= lat["p50_ms"] <= lat["max_ms"] <= 1e3 / 30.0 + 1e-6
    finally:
        s.close()
