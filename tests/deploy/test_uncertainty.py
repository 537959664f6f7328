"""The safety signal: metadata validation, scores, the servo's hold/report modes, the trial
runner after ``uncertain``, and the eval's flagged x failed table."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from deploy.core.clock import FakeClock
from deploy.core.interfaces import Frame, Pose
from deploy.policy.onnx_policy import (
    EnsembleOutput,
    ModelContractError,
    OnnxEnsemble,
    parse_metadata,
    vote,
)
from deploy.policy.servo import OUTCOMES, ServoConfig, run_correction
from deploy.policy.uncertainty import N_FEATURES, crop_features, disagreement
from deploy.trials.eval import uncertainty_stats
from deploy.trials.trial import SubtaskRecord, TransferRecord, TrialResult

ASSET = "regress_A_k4.onnx"


def _block(**over) -> dict:
    sub = {
        "disagreement_threshold": 0.5,
        "ood_threshold": 4.0,
        "feature_mean": [0.5] * 6 + [0.3],
        "feature_cov": np.diag([0.01] * N_FEATURES).tolist(),
    }
    block = {
        "version": 1,
        "quantile": 0.99,
        "p_term_gate": 0.5,
        "background": [0, 0, 0],
        "subtasks": {"pick": dict(sub), "place": dict(sub)},
    }
    block.update(over)
    return block


def _asset_meta(assets_dir: Path) -> dict:
    props = {p.key: p.value for p in onnx.load(str(assets_dir / ASSET)).metadata_props}
    return json.loads(props["ivs"])


def test_scores() -> None:
    same = np.tile([1.0, 0.0], (4, 1))
    assert disagreement(same, 1.0) == pytest.approx(0.0)
    opposed = np.array([[1.0, 0], [-1.0, 0], [0, 1.0], [0, -1.0]])
    assert disagreement(opposed, 1.0) == pytest.approx(2.0)  # spread 1 + (1 - R = 0)
    assert disagreement(same[:1], 1.0) == 0.0
    crop = np.zeros((4, 4, 3), np.uint8)
    crop[0, :2] = 255
    f = crop_features(crop, (0, 0, 0))
    assert f.shape == (N_FEATURES,) and f[:3] == pytest.approx([1, 1, 1]) and f[6] == 2 / 16
    assert not crop_features(np.zeros((4, 4, 3), np.uint8), (0, 0, 0)).any()


def _asset_with_meta(assets_dir: Path, md: dict, path: Path) -> Path:
    """A copy of the committed model at ``path`` whose IVS metadata is ``md``."""
    proto = onnx.load(str(assets_dir / ASSET))
    for p in proto.metadata_props:
        if p.key == "ivs":
            p.value = json.dumps(md)
    onnx.save(proto, str(path))
    return path


def _without_block(assets_dir: Path, tmp_path: Path) -> Path:
    """A copy of the committed model as older exports wrote it: no ``uncertainty`` block."""
    md = _asset_meta(assets_dir)
    md.pop("uncertainty", None)
    return _asset_with_meta(assets_dir, md, tmp_path / "no_unc.onnx")


def test_metadata_without_block_has_no_signal(assets_dir: Path, tmp_path: Path) -> None:
    pol = OnnxEnsemble(_without_block(assets_dir, tmp_path), warmup=0)
    assert pol.metadata.uncertainty is None and not pol.has_uncertainty
    out = pol.query(np.zeros((*pol.input_size, 3), np.uint8), "pick")
    assert out.valid and out.uncertain is None and out.disagreement is None and out.ood is None
    assert pol.describe()["uncertainty"] is None


def test_block_round_trips_through_a_model_file(assets_dir: Path, tmp_path: Path) -> None:
    md = _asset_meta(assets_dir)
    md["uncertainty"] = _block()
    path = _asset_with_meta(assets_dir, md, tmp_path / "with_unc.onnx")
    pol = OnnxEnsemble(path, warmup=0)
    u = pol.metadata.uncertainty
    assert u is not None and u.quantile == 0.99 and u.subtasks["place"].ood == 4.0
    out = pol.query(np.zeros((*pol.input_size, 3), np.uint8), "pick")
    assert out.disagreement is not None and out.ood is not None and isinstance(out.uncertain, bool)
    # a blank crop is far from features with mean 0.5: flagged as unlike the training crops
    assert out.ood > 4.0 and out.uncertain
    # fewer members than fitted on: no disagreement score, the OOD score still counts
    out = OnnxEnsemble(path, members=2, warmup=0).query(np.zeros((*pol.input_size, 3), np.uint8), 0)
    assert out.disagreement is None and out.uncertain


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"version": 2}, "uncertainty.version"),
        ({"quantile": 1.5}, "uncertainty.quantile"),
        ({"p_term_gate": "x"}, "uncertainty.p_term_gate"),
        ({"background": [0, 0]}, "uncertainty.background"),
        ({"background": [9, 9, 9]}, "uncertainty.background"),
        ({"subtasks": {"pick": {}}}, "uncertainty.subtasks.pick"),
        ({"subtasks": "no"}, "uncertainty.subtasks"),
    ],
)
def test_block_fields_are_validated(assets_dir: Path, change: dict, field: str) -> None:
    md = _asset_meta(assets_dir)
    md["uncertainty"] = _block(**change)
    with pytest.raises(ModelContractError, match=field.replace(".", r"\.")):
        parse_metadata(md, "model m.onnx")


@pytest.mark.parametrize(
    ("key", "value", "why"),
    [
        ("disagreement_threshold", -1.0, "disagreement_threshold"),
        ("ood_threshold", float("nan"), "ood_threshold"),
        ("feature_mean", [0.5] * 3, "feature_mean"),
        ("feature_cov", np.zeros((N_FEATURES, N_FEATURES)).tolist(), "positive definite"),
        ("feature_cov", np.triu(np.ones((N_FEATURES, N_FEATURES))).tolist(), "symmetric"),
    ],
)
def test_subtask_fields_are_validated(assets_dir: Path, key: str, value, why: str) -> None:
    md = _asset_meta(assets_dir)
    block = _block()
    block["subtasks"]["place"][key] = value
    md["uncertainty"] = block
    with pytest.raises(ModelContractError, match=f"uncertainty.subtasks.place.*{why}|{why}"):
        parse_metadata(md, "model m.onnx")


# --- the servo ------------------------------------------------------------------------------
class StillRobot:
    def __init__(self) -> None:
        self.pose, self.moves, self.holds = Pose(50.0, 30.0, 0.0), 0, 0

    def move_to(self, pose: Pose, speed: float | None = None) -> Pose:
        self.pose, self.moves = pose, self.moves + 1
        return pose

    def hold(self) -> None:
        self.holds += 1

    def commanded_pose(self) -> Pose:
        return self.pose


class Camera:
    """A live camera: each frame differs from the last (a repeated image would be stale)."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock, self.seq = clock, 0

    def read(self) -> Frame:
        self.seq += 1
        return Frame(np.full((8, 8, 3), self.seq % 256, np.uint8), self.clock.now(), self.seq)


class DisagreeingPolicy:
    """Members that disagree (flagged uncertain) for ``flagged`` queries, then agree and vote to
    terminate after ``stop_after`` queries."""

    lambda_mm, rate_hz = 1.0, 10.0

    def __init__(self, flagged: int = 100, stop_after: int = 8) -> None:
        self.flagged, self.stop_after, self.queries = flagged, stop_after, 0

    def query(self, crop: np.ndarray, subtask: str) -> EnsembleOutput:
        i, self.queries = self.queries, self.queries + 1
        bad = i < self.flagged
        a = (
            np.array([[1.0, 0], [-1.0, 0.2], [0, 1.0], [0.3, -1.0]])
            if bad
            else np.tile([1.0, 0], (4, 1))
        )
        p = np.full(4, 0.95 if i >= self.stop_after else 0.05)
        out = vote(a, p, 0.7, 3)
        from dataclasses import replace

        return replace(out, disagreement=disagreement(a, 1.0), ood=1.0, uncertain=bad)


def _run(policy, **cfg):
    clock = FakeClock()
    robot = StillRobot()
    res = run_correction(
        robot, Camera(clock), policy, lambda rgb, c: rgb, (4, 4), "pick", clock=clock,
        cfg=ServoConfig(**cfg),
    )  # fmt: skip
    return res, robot


def test_hold_mode_holds_and_ends_uncertain_after_n_ticks() -> None:
    assert "uncertain" in OUTCOMES
    pol = DisagreeingPolicy()
    res, robot = _run(pol, on_uncertain="hold", uncertain_ticks=3)
    assert res.outcome == "uncertain" and not res.terminated
    assert pol.queries == 3 and res.uncertain_count == 3 and res.uncertain
    assert robot.moves == 0 and res.updates == 0 and robot.holds >= 4  # each tick and finally
    assert res.max_disagreement == pytest.approx(disagreement(
        np.array([[1.0, 0], [-1.0, 0.2], [0, 1.0], [0.3, -1.0]]), 1.0))  # fmt: skip
    assert res.to_dict()["status"] == "uncertain"


def test_hold_mode_needs_consecutive_ticks() -> None:
    # two flagged ticks, then confident: the correction goes on and terminates
    res, robot = _run(DisagreeingPolicy(flagged=2, stop_after=6), on_uncertain="hold")
    assert res.outcome == "terminated" and res.uncertain_count == 2 and res.uncertain
    assert robot.moves == 4  # no move on the two flagged ticks


def test_report_mode_only_counts() -> None:
    res, robot = _run(DisagreeingPolicy(stop_after=8), on_uncertain="report", uncertain_ticks=3)
    assert res.outcome == "terminated" and res.updates == 8 and robot.moves == 8
    assert res.uncertain and res.uncertain_count == 9  # the terminating tick too
    assert res.max_ood == 1.0


def test_ignore_mode_and_no_signal() -> None:
    res, _ = _run(DisagreeingPolicy(stop_after=5), on_uncertain="ignore")
    assert res.outcome == "terminated" and not res.uncertain and res.max_disagreement is None


def test_servo_config_validates_the_mode() -> None:
    with pytest.raises(ValueError, match="on_uncertain"):
        ServoConfig(on_uncertain="maybe")
    with pytest.raises(ValueError, match="uncertain_ticks"):
        ServoConfig(uncertain_ticks=0)
    assert ServoConfig().on_uncertain == "report" and ServoConfig().uncertain_ticks == 3


# --- the trial runner -------------------------------------------------------------------------
@pytest.mark.parametrize("status", ["uncertain", "something new"])
def test_trial_runner_does_not_complete_after_uncertain(status: str) -> None:
    from deploy.policy.coarse import CoarsePolicy
    from deploy.rig.sim import SimSession
    from deploy.trials.trial import run_transfer

    s = SimSession.make("ideal", 4, render=False)
    coarse = CoarsePolicy(s.robot, s.clock)
    rec = run_transfer(
        coarse, s.clock, s.perceive, s.referee, 0, 0, 6, lambda kind, peg, xy: {"status": status}
    )
    assert not rec.pick_ok and rec.place_ok is None
    assert s.world.judge.held_block() is None and not s.world.judge.is_down()  # never descended
    rec = run_transfer(
        coarse, s.clock, s.perceive, s.referee, 1, 1, 7,
        lambda kind, peg, xy: None if kind == "pick" else {"status": status},
    )  # fmt: skip
    assert rec.pick_ok and rec.place_ok is False
    assert s.world.judge.held_block() == 1  # still in the jaws, not dropped


# --- the eval's table ---------------------------------------------------------------------
def _sub(kind: str, ok: bool, flagged: bool, status: str = "terminated") -> SubtaskRecord:
    return SubtaskRecord(kind, 0, 0, ok, {"status": status, "uncertain": flagged})


def test_eval_confusion_counts_scripted_records() -> None:
    subs = [
        _sub("pick", False, True),  # tp
        _sub("pick", False, True, "uncertain"),  # tp, held
        _sub("pick", True, True),  # fp
        _sub("pick", False, False),  # fn
        _sub("pick", True, False),  # tn
        _sub("pick", True, False),  # tn
        _sub("place", True, False),  # tn
        _sub("place", False, True),  # tp
    ]
    transfers = [TransferRecord(0, 0, 6, s.success, None, 1.0, [s]) for s in subs]
    transfers.append(TransferRecord(0, 0, 6, True, True, 1.0, [SubtaskRecord("pick", 0, 0, True)]))
    u = uncertainty_stats([TrialResult(0, transfers, 10.0)])
    p = u["pick"]
    assert p["corrections"] == 6 and p["flagged"] == 3 and p["failed"] == 3 and p["held"] == 1
    assert p["confusion"] == {"tp": 2, "fp": 1, "fn": 1, "tn": 2}
    assert p["precision"] == pytest.approx(2 / 3) and p["recall"] == pytest.approx(2 / 3)
    assert u["place"]["confusion"] == {"tp": 1, "fp": 0, "fn": 0, "tn": 1}
    assert u["place"]["precision"] == 1.0 and u["place"]["recall"] == 1.0
    assert u["all"]["corrections"] == 8 and u["all"]["confusion"]["tp"] == 3
    empty = uncertainty_stats([TrialResult(0, [], 0.0)])["pick"]
    assert empty["precision"] is None and empty["recall"] is None


def test_eval_flags_and_table(capsys) -> None:
    import deploy.cli

    assert deploy.cli.main(["eval", "--uncertain-ticks", "0", "--trials", "1"]) == 2
    assert "--uncertain-ticks" in capsys.readouterr().err
    a = deploy.cli.build_parser().parse_args(
        ["eval", "--policy", "ivs", "--model", __file__, "--on-uncertain", "hold"]
    )
    cfg = deploy.cli._eval_config(a)
    assert cfg.on_uncertain == "hold" and cfg.uncertain_ticks == 3
    sub = [_sub("pick", False, True, "uncertain"), _sub("place", True, False)]
    transfers = [TransferRecord(0, 0, 6, False, None, 1.0, sub)]
    u = uncertainty_stats([TrialResult(0, transfers, 1.0)])
    u.update(on_uncertain="hold", uncertain_ticks=3)
    summary = {
        "policy": "ivs", "instrument": "A", "trials": 1, "seed": 0, "mean_transfer_time_s": 0.0,
        "sim_time_s": 1.0, "wall_time_s": 1.0, "uncertainty": u,
        **{f"{k}s_{w}": 0 for k in ("pick", "place", "transfer") for w in ("succeeded", "attempted")},
    }  # fmt: skip
    table = deploy.cli.format_summary(summary)
    assert "pick flagged x failed" in table and "1/1 flagged, 1 held" in table
    assert "precision 100 %, recall 100 %" in table and "hold, 3 ticks" in table


def test_eval_config_validates_the_mode() -> None:
    from deploy.trials.eval import EvalConfig

    with pytest.raises(ValueError, match="on_uncertain"):
        EvalConfig(on_uncertain="hlod")
    with pytest.raises(ValueError, match="uncertain_ticks"):
        EvalConfig(uncertain_ticks=0)
