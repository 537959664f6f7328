"""Coarse policy + trial runner through the eval entry point, and the eval CLI's JSON."""

import json

import pytest

from deploy.cli import main as deploy_main
from deploy.trials.eval import EvalConfig, evaluate

FIELDS = [
    "policy",
    "instrument",
    "trials",
    "seed",
    "picks_attempted",
    "picks_succeeded",
    "places_attempted",
    "places_succeeded",
    "transfers_attempted",
    "transfers_succeeded",
    "pick_success_rate",
    "place_success_rate",
    "transfer_success_rate",
    "mean_transfer_time_s",
    "sim_time_s",
    "wall_time_s",
]


def test_ideal_instrument_never_fails():
    s, trials = evaluate(
        EvalConfig(instrument="ideal", trials=2, seed=11, workers=1), progress=False
    )
    assert s["transfers_attempted"] == 24 and s["transfer_success_rate"] == 1.0
    assert 5.0 < s["mean_transfer_time_s"] < 12.0  # the paper's range (UNCAL 8.7 s)
    assert s["tip_error"]["all"]["max_mm"] < 0.1


def test_a_failed_transfer_shortens_the_trial():
    s, trials = evaluate(EvalConfig(instrument="B", trials=2, seed=11, workers=1), progress=False)
    for t in trials:
        forward = t.transfers[:6]
        assert len(t.transfers) == 6 + sum(tr.success for tr in forward)
    assert s["transfer_success_rate"] < 1.0  # B's backlash makes places fail
    assert s["tip_error"]["all"]["mean_mm"] > 0.5


def test_eval_cli_writes_the_json(tmp_path):
    out = tmp_path / "u.json"
    rc = deploy_main(
        [
            "eval",
            "--policy",
            "uncal",
            "--instrument",
            "A",
            "--trials",
            "2",
            "--seed",
            "5",
            "--json",
            str(out),
            "--quiet",
            "--workers",
            "1",
        ]
    )
    assert rc == 0
    s = json.loads(out.read_text())
    for f in FIELDS:
        assert f in s, f
    assert 0.0 <= s["transfer_success_rate"] <= 1.0 and s["trials"] == 2


def test_eval_is_deterministic():
    a, _ = evaluate(EvalConfig(instrument="C", trials=1, seed=3, workers=1), progress=False)
    b, _ = evaluate(EvalConfig(instrument="C", trials=1, seed=3, workers=1), progress=False)
    for k in FIELDS:
        if k != "wall_time_s":
            assert a[k] == b[k], k


def test_ivs_needs_a_model(capsys):
    assert deploy_main(["eval", "--policy", "ivs", "--trials", "1"]) == 2
    assert "--model" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["no_such_profile", "/nonexistent/x.toml"])
def test_unknown_instrument_is_a_clear_error(bad, capsys):
    assert deploy_main(["eval", "--instrument", bad, "--trials", "1", "-q", "--workers", "1"]) == 1
    err = capsys.readouterr().err
    assert "no instrument profile" in err and "Traceback" not in err and "trial/s" not in err


def test_a_faulted_correction_never_completes_blind():
    from deploy.policy.coarse import CoarsePolicy
    from deploy.rig.sim import SimSession
    from deploy.trials.trial import run_transfer

    s = SimSession.make("ideal", 4, render=False)
    coarse = CoarsePolicy(s.robot, s.clock)
    rec = run_transfer(
        coarse, s.clock, s.perceive, s.referee, 0, 0, 6, lambda kind, peg, xy: {"status": "fault"}
    )
    assert not rec.pick_ok and rec.place_ok is None
    assert s.world.judge.held_block() is None and not s.world.judge.is_down()  # never descended
    rec = run_transfer(
        coarse,
        s.clock,
        s.perceive,
        s.referee,
        1,
        1,
        7,
        lambda kind, peg, xy: None if kind == "pick" else {"status": "aborted"},
    )
    assert rec.pick_ok and rec.place_ok is False
    assert s.world.judge.held_block() == 1  # still in the jaws, not dropped
