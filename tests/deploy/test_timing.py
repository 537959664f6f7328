"""Deadline pacing and per-section cycle timing."""

from __future__ import annotations

import logging

import pytest

from deploy.core.clock import FakeClock
from deploy.core.timing import SECTIONS, CycleTimer, Rate


class Ticker:
    """A fake wall timer: returns the value we set."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_rate_keeps_absolute_deadlines() -> None:
    clock = FakeClock(5.0)
    rate = Rate(clock, 10.0)
    wakeups = []
    for _ in range(5):
        clock.advance(0.03)  # work shorter than the period
        assert rate.sleep() is False
        wakeups.append(clock.now())
    assert wakeups == pytest.approx([5.1, 5.2, 5.3, 5.4, 5.5])
    assert rate.overruns == 0


def test_rate_overrun_skips_missed_deadlines() -> None:
    clock = FakeClock(0.0)
    rate = Rate(clock, 10.0)
    clock.advance(0.25)  # ran over two deadlines (0.1, 0.2)
    assert rate.sleep() is True
    assert clock.now() == pytest.approx(0.3)
    assert rate.sleep() is False and clock.now() == pytest.approx(0.4)
    assert rate.overruns == 1
    with pytest.raises(ValueError):
        Rate(clock, 0.0)


def test_no_drift_over_many_cycles() -> None:
    clock = FakeClock(1000.0)
    rate = Rate(clock, 10.0)
    for _ in range(10_000):
        rate.sleep()
    assert clock.now() == pytest.approx(2000.0, abs=1e-9)


def test_cycle_timer_sections_and_summary() -> None:
    tick = Ticker()
    timer = CycleTimer(period_s=0.1, timer=tick)
    durations = {"capture": 0.002, "preprocess": 0.001, "infer": 0.010, "command": 0.0005}
    for i in range(100):
        with timer.cycle():
            for name in SECTIONS:
                with timer.section(name):
                    tick.t += durations[name] * (3.0 if i == 99 else 1.0)
    timer.count_overrun()
    s = timer.summary()
    assert s["cycles"] == 100 and s["overruns"] == 1 and s["wall_overruns"] == 0
    assert set(s["sections"]) == set(SECTIONS)
    inf = s["sections"]["infer"]
    assert inf["n"] == 100 and inf["p50_ms"] == pytest.approx(10.0)
    assert inf["max_ms"] == pytest.approx(30.0)
    assert 10.0 <= inf["p99_ms"] <= 30.0
    assert s["cycle"]["p50_ms"] == pytest.approx(13.5)
    assert s["update_hz_max"] == pytest.approx(1000 / 13.5)


def test_wall_overruns_merge_and_empty() -> None:
    tick = Ticker()
    a = CycleTimer(period_s=0.1, timer=tick)
    with a.cycle():
        tick.t += 0.15
    assert a.wall_overruns == 1
    b = CycleTimer(period_s=0.1, timer=tick)
    with b.cycle(), b.section("infer"):
        tick.t += 0.05
    b.count_overrun(2)
    a.merge(b)
    assert a.cycles == 2 and a.overruns == 2 and a.samples("infer") == pytest.approx([0.05])
    empty = CycleTimer().summary()
    assert empty["cycles"] == 0 and empty["update_hz_max"] == 0.0
    assert empty["sections"]["capture"]["n"] == 0


def test_section_recorded_even_on_error(caplog: pytest.LogCaptureFixture) -> None:
    tick = Ticker()
    timer = CycleTimer(timer=tick)
    with pytest.raises(RuntimeError), timer.section("capture"):
        tick.t += 0.004
        raise RuntimeError("camera")
    assert timer.samples("capture") == pytest.approx([0.004])
    with caplog.at_level(logging.INFO, logger="deploy.core.timing"):
        timer.log_summary("test")
    assert "capture" in caplog.text
