"""OnnxEnsemble against tiny hand-built ONNX graphs (onnx.helper, no torch) that follow the
contract in docs/CONTRACTS.md, and one correction end to end through the real ensemble."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper  # noqa: E402

from deploy.core.clock import FakeClock  # noqa: E402
from deploy.core.interfaces import Frame, Pose  # noqa: E402
from deploy.policy.onnx_policy import (  # noqa: E402
    ModelContractError,
    OnnxEnsemble,
    default_kappa,
    parse_metadata,
    vote,
)
from deploy.policy.servo import ServoConfig, run_correction  # noqa: E402

S = 16  # crop size of the toy models


def metadata(**over) -> dict:
    d = {
        "format": "ivs-ensemble",
        "format_version": 1,
        "input": {
            "name": "image",
            "height": S,
            "width": S,
            "channels": 3,
            "dtype": "uint8",
            "layout": "NHWC",
        },
        "subtasks": ["pick", "place"],
        "members": 4,
        "preprocess": {"crop_size": S},
        "lambda_mm": 1.0,
        "nu_mm": 2.0,
        "omega": 0.7,
        "kappa": 3,
        "rate_hz": 10.0,
        "data_fingerprint": "test",
        "git_rev": "0",
        "created": "now",
        "train": {},
    }
    d.update(over)
    return d


def build_model(
    path: Path,
    actions: np.ndarray | None = None,
    w: np.ndarray | None = None,
    c: np.ndarray | None = None,
    b: np.ndarray | None = None,
    meta: dict | None = None,
    k: int = 4,
    size: int = S,
    image_dtype: int = TensorProto.UINT8,
) -> Path:
    """A K-member toy ensemble.

    action[k, n] = actions[k] (constant); p_term[k, n] = sigmoid(w_k * mean(image)/255 + c_k *
    subtask + b_k), so tests steer termination with the crop's brightness and the subtask.
    """
    actions = np.tile([[1.0, 0.0]], (k, 1)) if actions is None else np.asarray(actions)
    w = np.zeros(k) if w is None else np.asarray(w)
    c = np.zeros(k) if c is None else np.asarray(c)
    b = np.full(k, -5.0) if b is None else np.asarray(b)

    def const(name: str, arr: np.ndarray) -> onnx.NodeProto:
        t = helper.make_tensor(name, TensorProto.FLOAT, arr.shape, arr.astype(np.float32).ravel())
        return helper.make_node("Constant", [], [name], value=t)

    nodes = [
        const("A", actions.reshape(k, 1, 2)),
        const("W", w.reshape(k, 1)),
        const("C", c.reshape(k, 1)),
        const("B", b.reshape(k, 1)),
        const("inv255", np.array(1 / 255.0)),
        const("zero", np.array(0.0)),
        helper.make_node("Cast", ["image"], ["xf"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["xf"], ["m0"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Mul", ["m0", "inv255"], ["m"]),
        helper.make_node("Cast", ["subtask"], ["sf"], to=TensorProto.FLOAT),
        helper.make_node("Unsqueeze", ["m", "ax0"], ["m_k"]),
        helper.make_node("Unsqueeze", ["sf", "ax0"], ["s_k"]),
        helper.make_node("Mul", ["m_k", "W"], ["wm"]),
        helper.make_node("Mul", ["s_k", "C"], ["cs"]),
        helper.make_node("Add", ["wm", "cs"], ["z0"]),
        helper.make_node("Add", ["z0", "B"], ["z"]),
        helper.make_node("Sigmoid", ["z"], ["p_term"]),
        helper.make_node("Unsqueeze", ["m", "ax02"], ["m_n"]),
        helper.make_node("Mul", ["m_n", "zero"], ["m0n"]),
        helper.make_node("Add", ["m0n", "A"], ["action"]),
    ]
    inits = [
        helper.make_tensor("ax0", TensorProto.INT64, [1], [0]),
        helper.make_tensor("ax02", TensorProto.INT64, [2], [0, 2]),
    ]
    graph = helper.make_graph(
        nodes,
        "toy_ensemble",
        [
            helper.make_tensor_value_info("image", image_dtype, ["N", size, size, 3]),
            helper.make_tensor_value_info("subtask", TensorProto.INT64, ["N"]),
        ],
        [
            helper.make_tensor_value_info("action", TensorProto.FLOAT, [k, "N", 2]),
            helper.make_tensor_value_info("p_term", TensorProto.FLOAT, [k, "N"]),
        ],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    m = metadata(members=k) if meta is None else meta
    if m is not False:
        helper.set_model_props(model, {"ivs": json.dumps(m)})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def crop(value: int = 0) -> np.ndarray:
    return np.full((S, S, 3), value, dtype=np.uint8)


# --- metadata and loading ---------------------------------------------------------------------


def test_loads_and_reports_metadata(tmp_path: Path) -> None:
    ens = OnnxEnsemble(build_model(tmp_path / "m.onnx"), threads=1, warmup=1)
    assert ens.members == 4 and ens.kappa == 3 and ens.omega == pytest.approx(0.7)
    assert ens.input_size == (S, S) and ens.subtasks == ("pick", "place")
    assert ens.lambda_mm == 1.0 and ens.rate_hz == 10.0
    assert ens.preprocess_config == {"crop_size": S}
    d = ens.describe()
    assert d["members_in_model"] == 4 and d["input"] == [S, S, 3]
    json.dumps(d)


def test_query_mean_action_and_votes(tmp_path: Path) -> None:
    acts = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, -1.0]])
    # p_term = sigmoid(10 * brightness - 5): dark crop -> ~0.007, white crop -> ~0.993
    path = build_model(tmp_path / "m.onnx", actions=acts, w=np.full(4, 10.0))
    ens = OnnxEnsemble(path, warmup=0)
    out = ens.query(crop(0), "pick")
    assert out.valid and not out.terminate and out.votes == 0
    np.testing.assert_allclose(out.mean_action, acts.mean(axis=0), atol=1e-6)
    assert out.actions.shape == (4, 2) and out.p_term.shape == (4,)
    out = ens.query(crop(255), "place")
    assert out.terminate and out.votes == 4


def test_first_j_members_and_kappa_scaling(tmp_path: Path) -> None:
    acts = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, -1.0]])
    # members 0, 1 vote terminate on a white crop; 2, 3 never do.
    path = build_model(
        tmp_path / "m.onnx", actions=acts, w=np.array([10.0, 10.0, 0.0, 0.0]), b=np.full(4, -5.0)
    )
    full = OnnxEnsemble(path, warmup=0)
    assert not full.query(crop(255), "pick").terminate  # 2 votes < kappa 3
    two = OnnxEnsemble(path, members=2, warmup=0)
    assert two.kappa == 2  # ceil(3 * 2 / 4)
    out = two.query(crop(255), "pick")
    assert out.terminate and out.actions.shape == (2, 2)
    np.testing.assert_allclose(out.mean_action, acts[:2].mean(axis=0), atol=1e-6)
    loose = OnnxEnsemble(path, kappa=2, omega=0.5, warmup=0)
    assert loose.query(crop(255), "pick").terminate
    assert default_kappa(3, 4, 1) == 1 and default_kappa(3, 4, 4) == 3
    assert default_kappa(6, 8, 4) == 3


def test_subtask_selects_head(tmp_path: Path) -> None:
    # p_term = sigmoid(10 * subtask - 5): only "place" (index 1) terminates.
    path = build_model(tmp_path / "m.onnx", c=np.full(4, 10.0))
    ens = OnnxEnsemble(path, warmup=0)
    assert not ens.query(crop(), "pick").terminate
    assert ens.query(crop(), "place").terminate
    assert ens.query(crop(), 1).terminate
    with pytest.raises(ValueError, match="unknown subtask"):
        ens.query(crop(), "push")


def test_nan_and_inf_outputs_are_invalid(tmp_path: Path) -> None:
    acts = np.array([[1.0, 0.0], [np.nan, 0.0], [1.0, 0.0], [1.0, 0.0]])
    ens = OnnxEnsemble(build_model(tmp_path / "nan.onnx", actions=acts), warmup=0)
    out = ens.query(crop(), "pick")
    assert not out.valid and not out.terminate
    np.testing.assert_array_equal(out.mean_action, [0.0, 0.0])
    acts = np.array([[1.0, 0.0], [np.inf, 0.0], [1.0, 0.0], [1.0, 0.0]])
    ens = OnnxEnsemble(build_model(tmp_path / "inf.onnx", actions=acts), warmup=0)
    assert not ens.query(crop(), "pick").valid
    # A NaN termination logit gives a NaN probability: invalid too, never "terminate".
    ens = OnnxEnsemble(build_model(tmp_path / "p.onnx", b=np.array([np.nan, 9, 9, 9])), warmup=0)
    out = ens.query(crop(), "pick")
    assert not out.valid and not out.terminate


def test_vote_rule_directly() -> None:
    a = np.ones((4, 2))
    assert vote(a, [0.7, 0.7, 0.7, 0.0], 0.7, 3).terminate  # >= omega counts
    assert not vote(a, [0.69, 0.9, 0.9, 0.0], 0.7, 3).terminate
    assert not vote(a, [1.2, 0.9, 0.9, 0.9], 0.7, 3).valid  # probability out of range
    assert not vote(np.ones((3, 2)), [0.9] * 4, 0.7, 3).valid  # shape mismatch


def test_rejects_wrong_crop(tmp_path: Path) -> None:
    ens = OnnxEnsemble(build_model(tmp_path / "m.onnx"), warmup=0)
    with pytest.raises(ValueError, match="crop must be uint8"):
        ens.query(np.zeros((S, S, 3), np.float32), "pick")
    with pytest.raises(ValueError, match="crop must be uint8"):
        ens.query(np.zeros((S + 1, S, 3), np.uint8), "pick")


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"format": "other"}, "format is 'other'"),
        ({"format_version": 2}, "format_version 2 is not supported"),
        ({"subtasks": ["pick", "drop"]}, "expected exactly \\['pick', 'place'\\]"),
        ({"input": {**metadata()["input"], "height": S + 2}}, "does not match the metadata"),
        ({"input": {**metadata()["input"], "layout": "NCHW"}}, "expected 'NHWC'"),
        ({"members": 3}, "has 4 members, metadata says 3"),
        ({"kappa": 5}, "'kappa' must be <= 4"),
        ({"omega": 1.5}, "'omega' must be a number"),
        ({"lambda_mm": "1"}, "'lambda_mm' must be a number"),
    ],
)
def test_metadata_mismatch_refuses(tmp_path: Path, over: dict, message: str) -> None:
    path = build_model(tmp_path / "bad.onnx", meta=metadata(**over))
    with pytest.raises(ModelContractError, match=message):
        OnnxEnsemble(path, warmup=0)


def test_missing_metadata_and_fields(tmp_path: Path) -> None:
    with pytest.raises(ModelContractError, match="no 'ivs' metadata"):
        OnnxEnsemble(build_model(tmp_path / "none.onnx", meta=False), warmup=0)
    m = metadata()
    del m["preprocess"]
    with pytest.raises(ModelContractError, match="'preprocess' is missing"):
        OnnxEnsemble(build_model(tmp_path / "nopre.onnx", meta=m), warmup=0)
    with pytest.raises(ModelContractError, match="not valid JSON"):
        parse_metadata("{not json")
    with pytest.raises(FileNotFoundError):
        OnnxEnsemble(tmp_path / "absent.onnx")


def test_graph_contract_checked(tmp_path: Path) -> None:
    path = build_model(tmp_path / "f.onnx", image_dtype=TensorProto.FLOAT)
    with pytest.raises(ModelContractError, match="tensor\\(float\\), expected tensor\\(uint8\\)"):
        OnnxEnsemble(path, warmup=0)


def test_bad_overrides(tmp_path: Path) -> None:
    path = build_model(tmp_path / "m.onnx")
    with pytest.raises(ModelContractError, match="members must be 1..4"):
        OnnxEnsemble(path, members=5, warmup=0)
    with pytest.raises(ValueError, match="kappa must be in 1..2"):
        OnnxEnsemble(path, members=2, kappa=3, warmup=0)
    with pytest.raises(ValueError, match="omega"):
        OnnxEnsemble(path, omega=0.0, warmup=0)
    with pytest.raises(ValueError, match="threads"):
        OnnxEnsemble(path, threads=0, warmup=0)


# --- one correction through the real ensemble ---------------------------------------------


class _Robot:
    """Minimal robot: the setpoint jumps to each target (enough for this end-to-end test)."""

    def __init__(self) -> None:
        self.pose = Pose(50.0, 30.0, 0.0)
        self.holds = 0

    def move_to(self, pose: Pose, speed: float | None = None) -> Pose:
        self.pose = pose
        return pose

    def hold(self) -> None:
        self.holds += 1

    def commanded_pose(self) -> Pose:
        return self.pose


class _BrighteningCamera:
    """Frames get brighter as the robot moves right: the toy model terminates at x >= 53."""

    def __init__(self, robot: _Robot, clock: FakeClock) -> None:
        self.robot, self.clock, self.seq = robot, clock, 0

    def read(self) -> Frame:
        self.seq += 1
        value = 255 if self.robot.pose.x >= 53.0 - 1e-9 else 0
        return Frame(np.full((40, 40, 3), value, np.uint8), self.clock.now(), self.seq)

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy)


def test_correction_end_to_end_with_onnx(tmp_path: Path) -> None:
    path = build_model(tmp_path / "m.onnx", w=np.full(4, 10.0))
    ens = OnnxEnsemble(path, warmup=1)
    clock = FakeClock()
    robot = _Robot()
    cam = _BrighteningCamera(robot, clock)

    def pre(rgb: np.ndarray, center: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(rgb[:S, :S])

    # the toy camera is noise-free (a dark frame until x >= 53): identical frames are not stale
    cfg = ServoConfig(identical_frames_stale=False)
    res = run_correction(robot, cam, ens, pre, (20.0, 20.0), "pick", clock=clock, cfg=cfg)
    assert res.outcome == "terminated"
    assert res.updates == 3 and math.isclose(res.distance_mm, 3.0)
    assert robot.pose.x == pytest.approx(53.0)
    assert res.time_s == pytest.approx(0.3)
    assert res.timing["sections"]["infer"]["n"] == 4
    assert res.config["rate_hz"] == 10.0 and res.config["step_mm"] == 1.0
    assert ServoConfig().resolve(ens).speed_mm_s == pytest.approx(4.0)  # pace 0.4 x 1 mm x 10 Hz
