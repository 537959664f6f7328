"""The RGB-D localisation: layout fit, refusals, block poses on simulator frames, block ids."""

from __future__ import annotations

import math
import subprocess
import sys

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deploy.core import kit
from deploy.vision.perception import (
    BlockTracker,
    BoardNotFound,
    FitResidualTooHigh,
    PerceptionConfig,
    PerceptionError,
    SeenBlock,
    VisionObservation,
    fit_similarity,
    locate_board,
    perceive_frame,
)

NOMINAL = np.array([[7.5, 0.0, 416 - 7.5 * 50.7], [0.0, -7.5, 272 + 7.5 * 31.5]])
SHAPE = (544, 832)


def _mount(rot_deg: float, scale: float, off: tuple[float, float]) -> np.ndarray:
    c = np.array([SHAPE[1] / 2, SHAPE[0] / 2])
    t = math.radians(rot_deg)
    m = scale * np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    return np.column_stack([m @ NOMINAL[:, :2], m @ (NOMINAL[:, 2] - c) + c + np.asarray(off)])


def _pegs_image(true: np.ndarray, hidden=(), moved: dict | None = None) -> np.ndarray:
    """A synthetic height image: board at 0, peg tops at 23.5 mm (antialiased edges off)."""
    h = np.zeros(SHAPE, np.float32)
    s = math.sqrt(abs(np.linalg.det(true[:, :2])))
    for i, p in enumerate(kit.PEGS_MM):
        if i in hidden:
            continue
        p = p + np.asarray((moved or {}).get(i, (0.0, 0.0)))
        u, v = (p @ true[:, :2].T + true[:, 2]) * 16
        cv2.circle(h, (int(round(u)), int(round(v))), int(round(kit.PEG_RADIUS_MM * s * 16)),
                   kit.PEG_HEIGHT_MM, -1, cv2.LINE_8, 4)  # fmt: skip
    return h


@settings(max_examples=25, deadline=None)
@given(
    rot=st.floats(-3.0, 3.0),
    scale=st.floats(0.97, 1.03),
    off=st.tuples(st.floats(-6.0, 6.0), st.floats(-6.0, 6.0)),
    hidden=st.sets(st.integers(0, 11), max_size=6),
)
def test_layout_fit_recovers_the_true_mapping(rot, scale, off, hidden) -> None:
    true = _mount(rot, scale, off)
    fit = locate_board(_pegs_image(true, hidden), NOMINAL)
    assert set(fit.pegs_seen) == set(range(12)) - hidden
    err_px = np.abs(fit.board_to_px[:, :2] @ kit.PEGS_MM.T + fit.board_to_px[:, 2:3]
                    - (true[:, :2] @ kit.PEGS_MM.T + true[:, 2:3]))  # fmt: skip
    assert err_px.max() < 0.5 and fit.residual_mm < 0.05


def test_similarity_fit_keeps_the_mirror_of_image_axes() -> None:
    xy = kit.PEGS_MM[:4]
    a = fit_similarity(xy, xy @ NOMINAL[:, :2].T + NOMINAL[:, 2], hand=-1.0)
    np.testing.assert_allclose(a, NOMINAL, atol=1e-9)


def test_refuses_a_frame_without_a_board() -> None:
    with pytest.raises(BoardNotFound, match="board not found"):
        locate_board(np.zeros(SHAPE, np.float32), NOMINAL)
    with pytest.raises(BoardNotFound):  # the board is 20 mm from where the prior says
        locate_board(_pegs_image(_mount(0, 1, (150.0, 0.0))), NOMINAL)
    with pytest.raises(BoardNotFound):  # too few pegs visible
        locate_board(_pegs_image(NOMINAL, hidden=range(8)), NOMINAL)


def test_refuses_a_fit_with_a_high_residual() -> None:
    # A bent layout: five pegs moved by 1.1 mm each leave no consistent similarity.
    moved = {0: (1.1, 0), 2: (0, 1.1), 6: (-1.1, 0), 9: (0, -1.1), 11: (1.1, 1.1)}
    cfg = PerceptionConfig(inlier_mm=1.6)
    with pytest.raises(FitResidualTooHigh, match="residual"):
        locate_board(_pegs_image(NOMINAL, moved=moved), NOMINAL, cfg)
    with pytest.raises(PerceptionError, match="aligned"):
        perceive_frame(np.zeros((10, 10, 3), np.uint8), _pegs_image(NOMINAL), NOMINAL)


def _yaw_err(a: float, b: float) -> float:
    d = (a - b) % (2 * math.pi / 3)
    return math.degrees(min(d, 2 * math.pi / 3 - d))


@pytest.mark.parametrize("camera", ["default", "mount_left", "noisy_depth"])
def test_blocks_on_simulator_frames(camera: str) -> None:
    from sim2d import PEGS_MM, PegWorld, Pose

    w = PegWorld("A", seed=11, camera=camera, depth=True)
    w.stage.teleport_tool(Pose(41.7, 40.0, 0.3))  # the shaft hides part of the scene
    w.height.value = w.height.target = 0.3
    f = w.camera.read()
    obs = perceive_frame(f.rgb, f.height, w.camera.affine)
    truth = {b.peg_id: b for b in w.judge.blocks()}
    assert obs.fit.residual_mm < 0.1
    assert np.linalg.norm(obs.pegs - PEGS_MM, axis=1).mean() < 0.1
    seen = {b.peg_id for b in obs.blocks}
    assert seen | set(obs.occluded_pegs) >= set(truth) and seen <= set(truth)
    for b in obs.blocks:
        t = truth[b.peg_id]
        assert math.hypot(b.x - t.x, b.y - t.y) < 0.4
        assert _yaw_err(b.yaw, t.yaw) < 2.0


def _obs(blocks: dict[int, tuple[float, float]], occluded=()) -> VisionObservation:
    bl = [SeenBlock(-1, p, float(kit.PEGS_MM[p][0]), float(kit.PEGS_MM[p][1]), y)
          for p, (y, _) in blocks.items()]  # fmt: skip
    return VisionObservation(kit.PEGS_MM.copy(), bl, None, tuple(occluded))  # type: ignore[arg-type]


def test_tracker_keeps_ids_over_a_trial() -> None:
    tr = BlockTracker()
    ids = lambda o: {b.block_id: b.peg_id for b in o.blocks if not b.stale}  # noqa: E731
    first = tr.assign(_obs({p: (0.1 * p, 0) for p in range(6)}))
    assert ids(first) == {i: i for i in range(6)}  # block i on left peg i
    held = tr.assign(_obs({p: (0.1 * p, 0) for p in (0, 1, 3, 4, 5)}))  # block 2 in the jaws
    assert ids(held) == {0: 0, 1: 1, 3: 3, 4: 4, 5: 5}
    placed = tr.assign(_obs({p: (0.1, 0) for p in (0, 1, 3, 4, 5, 7)}))
    assert ids(placed)[2] == 7
    # Block 3 is lost (a failed place); later block 4 moves to peg 8: it keeps its own id.
    tr.assign(_obs({p: (0.1, 0) for p in (0, 1, 4, 5, 7)}))
    tr.assign(_obs({p: (0.1, 0) for p in (0, 1, 5, 7)}))
    moved = tr.assign(_obs({p: (0.1, 0) for p in (0, 1, 5, 7, 8)}))
    assert ids(moved)[4] == 8 and 3 not in ids(moved)
    # A peg hidden by the tool: its block is reported from memory, marked stale.
    hidden = tr.assign(_obs({p: (0.1, 0) for p in (0, 5, 7, 8)}, occluded=(1,)))
    stale = [b for b in hidden.blocks if b.stale]
    assert [(b.block_id, b.peg_id) for b in stale] == [(1, 1)]


def test_bench_script_runs(repo_root) -> None:
    out = subprocess.run(
        [sys.executable, str(repo_root / "scripts" / "bench_perception.py"), "--scenes", "2",
         "--seed", "100", "--profiles", "mount_left", "drawn", "--json", "-"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    import json

    res = json.loads(out.stdout)
    assert [r["profile"] for r in res["profiles"]] == ["mount_left", "drawn"]
    assert res["totals"]["wrong_peg"] == 0


def test_eval_cli_with_vision_perception(tmp_path, capsys) -> None:
    import json

    from deploy.cli import main as deploy_main

    out = tmp_path / "v.json"
    args = ["eval", "--trials", "1", "--seed", "3002", "--workers", "1", "-q"]
    rc = deploy_main(
        [*args, "--perception", "vision", "--camera", "mount_left", "--json", str(out)]
    )
    assert rc == 0
    s = json.loads(out.read_text())
    assert s["provenance"]["perception"]["mode"] == "vision"
    assert s["provenance"]["perception"]["camera"] == "mount_left"
    assert s["transfers_attempted"] >= 6
    assert deploy_main([*args, "--perception", "truth", "--camera", "mount_left"]) == 2
    assert "--perception vision" in capsys.readouterr().err
    assert deploy_main([*args, "--perception", "vision", "--camera", "no_such_mount"]) == 1
    assert "unknown camera profile" in capsys.readouterr().err


def test_a_block_hidden_under_a_held_block_is_occluded_not_gone() -> None:
    from sim2d import PegWorld, Pose, geometry

    w = PegWorld("ideal", seed=4000, depth=True)
    roll = w.judge.block(1).yaw + geometry.grasp_points(0.0, 0.0, 0.0)[1][0]
    w.stage.teleport_tool(Pose(41.7, 31.5, roll), down=True)
    w.stage.put_in_jaws(4, (0.0, 0.0), wall=0)  # block 4, turned like block 1, lifted ...
    held = w.judge.block(4)
    tip = w.judge.tip_pose()
    over = np.array(kit.PEGS_MM[1]) - (held.x - tip.x, held.y - tip.y)
    w.stage.teleport_tool(Pose(float(over[0]), float(over[1]), tip.roll), jaw_open=False)
    w.height.value = w.height.target = 0.0  # ... and carried right over block 1 on peg 1
    obs = perceive_frame(None, w.render_height(), w.camera.affine)
    assert 1 in obs.occluded_pegs and 1 not in {b.peg_id for b in obs.blocks}
    tr = BlockTracker()
    tr.last = {1: SeenBlock(1, 1, 12.5, 31.5, 0.2)}
    tr.last_frame = {1: 0}
    assert [(b.block_id, b.stale) for b in tr.assign(obs).blocks if b.peg_id == 1] == [(1, True)]


def test_vision_perception_through_a_trial() -> None:
    from deploy.policy.coarse import CoarsePolicy
    from deploy.rig.sim import SimSession
    from deploy.trials.trial import run_trial

    s = SimSession.make("ideal", 3001, render=False, perception="vision", camera="mount_right")
    judge, seen = s.world.judge, []

    def perceive():
        obs = s.perceive()
        for b in obs.blocks:  # every id names the block the judge has on that peg
            if not b.stale:
                assert judge.block(b.block_id).peg_id == b.peg_id
        seen.append(len(obs.blocks))
        return obs

    trial = run_trial(CoarsePolicy(s.robot, s.clock), s.clock, perceive, s.referee, 3001)
    assert len(trial.transfers) == 12 and all(t.success for t in trial.transfers)
    assert seen[0] == 6 and not s.vision.refusals


def test_a_block_resting_off_centre_within_the_holes_clearance() -> None:
    from sim2d import PegWorld

    w = PegWorld("ideal", seed=4001, camera="mount_left", depth=True)
    b = w.blocks[1]  # real blocks sit anywhere within the hole's 2.45 mm of clearance
    b.x, b.y = b.x + 1.6, b.y - 1.2
    obs = perceive_frame(None, w.render_height(), w.camera.affine)
    seen = next(o for o in obs.blocks if o.peg_id == 1)
    assert math.hypot(seen.x - b.x, seen.y - b.y) < 0.3 and _yaw_err(seen.yaw, b.yaw) < 1.5
