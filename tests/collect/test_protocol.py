"""The collection protocol: trial order, resume, the scripted supervisor and the keyboard teleop
on the simulator, driven through the real entry functions with tiny budgets."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from pictures import picture

import sim2d
from collect.cli import main
from collect.operators import ScriptedKeys, TerminalKeys
from collect.protocol import ProtocolConfig, pending, progress_text, trial_seed
from collect.record import SimRecordConfig, TeleopConfig, record_sim, record_teleop
from collect.store import DemoReader, check_store


def test_trials_are_rep_major_and_resume_from_counts() -> None:
    cfg = ProtocolConfig(reps=2, pegs=(0, 5))
    todo = pending({}, cfg)
    assert todo[:4] == [("pick", 0, 0), ("place", 0, 0), ("pick", 5, 0), ("place", 5, 0)]
    assert len(todo) == cfg.total == 8
    assert pending({("pick", 0): 2, ("place", 0): 1}, cfg)[0] == ("pick", 5, 0)
    assert pending({(s, p): 2 for s in ("pick", "place") for p in (0, 5)}, cfg) == []
    text = progress_text({("pick", 0): 1}, cfg)
    assert "progress 1/8" in text and "1/2" in text
    assert trial_seed(3, "pick", 4, 1, 0) == trial_seed(3, "pick", 4, 1, 0)
    assert len({trial_seed(3, s, p, r, a) for s in ("pick", "place") for p in range(3)
                for r in range(3) for a in range(2)}) == 36  # fmt: skip


def _digests(path: Path) -> dict[tuple[str, int, int], str]:
    """(subtask, peg, seed) -> digest: identifies what each demonstration recorded."""
    r = DemoReader(path)
    m = r.meta
    return {(s, p, sd): d for s, p, sd, d in zip(m["subtask"], m["peg"], m["seed"], m["digest"], strict=True)}  # fmt: skip


def test_scripted_collection_resumes_and_replays_identically(tmp_path: Path) -> None:
    proto = ProtocolConfig(reps=1, pegs=(2, 7), seed=11)
    full = tmp_path / "full"
    s = record_sim(SimRecordConfig(out=full, protocol=proto, progress=False))
    assert s["session"]["complete"] and s["episodes"] == 4
    r = DemoReader(full)
    assert r.counts() == {("pick", 2): 1, ("place", 2): 1, ("pick", 7): 1, ("place", 7): 1}
    ep = r.episode(1)
    assert ep.meta["subtask"] == "place" and ep.meta["operator"] == "scripted-supervisor"
    assert ep.meta["instrument"] == "A" and ep.meta["seed"] == trial_seed(11, "place", 2, 0, 0)
    cam = r.attrs["camera"]
    assert ep.data["rgb"].shape[1:] == (cam["height"], cam["width"], 3)
    assert 0 < ep.meta["peg_px"][0] < cam["width"] and 0 < ep.meta["peg_px"][1] < cam["height"]
    assert (ep.data["jaw_open"] == 0).all() and (r.episode(0).data["jaw_open"] == 1).all()
    np.testing.assert_allclose(np.diff(ep.data["t"])[:-1], 0.2, atol=1e-6)
    assert 3 <= ep.num_frames <= 30
    # The supervisor ends near the goal: the true tip's last error against the grasp point or
    # the peg (measured by the recorder against the simulator's truth) is small, and every
    # demonstration would have succeeded; the tip moved to get there.
    assert np.linalg.norm(ep.data["sim_true_tip_xy"][-1] - ep.data["sim_true_tip_xy"][0]) > 0
    for kind in ("pick", "place"):
        sup = s["supervisor"][kind]
        assert sup["end_error_p95_mm"] < 1.5 and sup["would_succeed"] == 1.0, (kind, sup)
    assert check_store(full).ok

    # Resuming a complete store records nothing.
    again = record_sim(SimRecordConfig(out=full, protocol=proto, progress=False))
    assert again["session"]["accepted"] == 0 and again["fingerprint"] == s["fingerprint"]

    # A session interrupted after the picks, resumed for the rest: the same demonstrations.
    part = tmp_path / "part"
    record_sim(SimRecordConfig(out=part, protocol=ProtocolConfig(reps=1, pegs=(2, 7), seed=11,
                                                                  subtasks=("pick",)), progress=False))  # fmt: skip
    record_sim(SimRecordConfig(out=part, protocol=proto, progress=False))
    assert _digests(part) == _digests(full)


def test_keyboard_teleop_accept_redo_pause_quit(tmp_path: Path) -> None:
    out = tmp_path / "demos"
    png = tmp_path / "view.png"
    keys = ScriptedKeys(
        ["right", "right", "up", "enter", "r"]  # first try: end, then redo at the review
        + ["left", "p", "right", "right", None, "p", "D"]  # rights ignored while paused
        + [None] * 10  # let the move finish
        + ["enter", "a"]  # end and accept
        + ["w", "r"]  # redo while recording
        + ["enter", "a"]  # the next trial: accept
        + ["q"]  # quit during the third trial
    )
    log_path = tmp_path / "log.txt"
    with log_path.open("w") as log:
        s = record_teleop(
            TeleopConfig(out=out, protocol=ProtocolConfig(reps=1, pegs=(4, 5)), user="tester",
                         view_png=png, realtime=False),
            keys=keys, out=log,
        )  # fmt: skip
    assert keys.remaining == 0
    assert s["episodes"] == 2 and s["session"]["redone"] == 2 and s["session"]["quit"] is True
    r = DemoReader(out)
    assert [m for m in r.meta["subtask"]] == ["pick", "place"]
    assert set(r.meta["operator"]) == {"teleop:tester"}
    # Keys moved the tool: left 0.5 mm, then D = 5 steps right; nothing while paused.
    xy = r.episode(0).data["encoder_xy"]
    assert xy[-1, 0] - xy[0, 0] == pytest.approx(-0.5 + 2.5, abs=0.02)
    assert xy[-1, 1] == pytest.approx(xy[0, 1], abs=0.02)
    picture(png)
    text = log_path.read_text()
    assert "progress 0/4" in text and "progress 2/4" in text and "paused" in text


def test_keyboard_teleop_quit_discards_in_flight(tmp_path: Path) -> None:
    out = tmp_path / "demos"
    keys = ScriptedKeys(["right", "right", "q"])
    with open(os.devnull, "w") as devnull:
        s = record_teleop(
            TeleopConfig(out=out, protocol=ProtocolConfig(reps=1, pegs=(0,)), view_png=None,
                         realtime=False),
            keys=keys, out=devnull,
        )  # fmt: skip
    assert s["session"]["quit"] and s["episodes"] == 0


def test_terminal_keys_read_a_pty() -> None:
    import pty

    master, slave = pty.openpty()
    try:
        with os.fdopen(slave, "r", closefd=False) as stream, TerminalKeys(stream) as keys:
            os.write(master, b"\x1b[Aa\r q")
            got = [keys.get(0.5) for _ in range(5)]
            assert got == ["up", "a", "enter", "space", "q"]
            assert keys.get(0.01) is None
    finally:
        os.close(master)
        os.close(slave)


def test_cli_sim(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demos"
    args = ["sim", "--out", str(out), "--reps", "1", "--pegs", "9", "--no-progress", "--json", "-"]
    assert main(args) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 2 and s["frames"]["pick"] > 0 and s["frames"]["place"] > 0
    assert main(["verify", str(out)]) == 0


def test_cli_sim_start_radius_is_recorded_and_checked(tmp_path: Path, capsys) -> None:
    from collect.store import DemoReader

    out = tmp_path / "demos"
    args = ["sim", "--out", str(out), "--reps", "1", "--pegs", "2", "--subtasks", "pick"]
    assert main([*args, "--start-radius", "7.5", "--no-progress", "-q"]) == 0
    assert DemoReader(out).attrs["producer"]["stage"]["start_radius_mm"] == 7.5
    assert main([*args, "--start-radius", "0", "-q"]) == 2
    assert "--start-radius" in capsys.readouterr().err


def test_start_offsets_spread_over_area_or_distance() -> None:
    import numpy as np

    from collect.sim_backend import SimStageConfig, start_offset

    for spread, median in (("area", 12 / np.sqrt(2)), ("radius", 6.0)):
        cfg = SimStageConfig(start_radius_mm=12.0, start_spread=spread)
        rng = np.random.default_rng(0)
        d = np.hypot(*np.array([start_offset(rng, cfg) for _ in range(4000)]).T)
        assert d.max() <= 12.0 and abs(np.median(d) - median) < 0.3, spread
    with pytest.raises(ValueError, match="start_spread"):
        SimStageConfig(start_spread="ring")


def _staged_picks(share: float | None, n: int = 8) -> list[tuple[float, float]]:
    """Stage ``n`` pick trials; each one's true tip when recording starts, in its grasp point's
    wall frame (outward normal, along the wall; mm)."""
    from collect.protocol import Trial
    from collect.sim_backend import SimBackend, SimStageConfig
    from sim2d.geometry import grasp_error, grasp_points

    stage = SimStageConfig() if share is None else SimStageConfig(pick_across_share=share)
    backend = SimBackend(sim2d.PegWorld("A", seed=0), stage)
    out = []
    for rep in range(n):
        scene = backend.stage(Trial("pick", 3, rep, 0, trial_seed(5, "pick", 3, rep, 0)))
        b = backend.world.judge.block(scene.truth.block_id)
        wall = int(np.argmin(np.abs(grasp_points(b.x, b.y, b.yaw)[1])))
        tip = backend.world.judge.tip_pose().xy()
        out.append(grasp_error(tip, np.array([b.x, b.y]), b.yaw, wall))
    return out


# The first eight pick starts of peg 3 (base seed 5) as the stage drew them before the across
# share existed, in the grasp point's wall frame: share 0 must stage exactly these (the
# reproduction's paper protocol records with it).
DISC_STARTS = [(-8.224, 1.9841), (5.9923, 2.2428), (-4.7797, 9.7123), (5.7548, -7.9178),
               (-7.3407, -3.7225), (3.7207, 0.604), (1.4039, -0.8309), (4.729, 6.7764)]  # fmt: skip


def test_pick_across_share() -> None:
    from collect.sim_backend import SimStageConfig

    assert np.allclose(_staged_picks(0.0), DISC_STARTS, atol=1e-3)

    # share 1 puts every start across the block, on the jaws' axis 6-14 mm in, within 2 mm along
    # the wall (the approach move through A's cable ends within a millimetre of the start)
    def across(dn: float, dt: float) -> bool:
        return -15.0 <= dn <= -5.0 and abs(dt) <= 3.0

    assert sum(across(*x) for x in DISC_STARTS) == 1  # a disc start lands there now and then
    assert all(across(*x) for x in _staged_picks(1.0))
    with pytest.raises(ValueError, match="pick_across_share"):
        SimStageConfig(pick_across_share=1.5)
    with pytest.raises(ValueError, match="across_depth_mm"):
        SimStageConfig(across_depth_mm=(8.0, 4.0))
    with pytest.raises(ValueError, match="across_depth_mm"):
        SimStageConfig(across_depth_mm=(8.0,))
