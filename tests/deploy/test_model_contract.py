"""The model contract on the deploy side, against the committed regression model with its
metadata edited (``onnx``): every hostile edit is refused naming the field, the pace limits are
deploy's whatever the file says, and a ``--model`` that is not a regular file says what it is."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from deploy.daemon.probe import MODEL_EDITS  # noqa: E402
from deploy.daemon.session import check_pace  # noqa: E402
from deploy.policy.onnx_policy import (  # noqa: E402
    MAX_LAMBDA_MM,
    MAX_RATE_HZ,
    MAX_SPEED_MM_S,
    METADATA_KEY,
    SUBTASKS,
    ModelContractError,
    ModelFileError,
    OnnxEnsemble,
    read_model_file,
)
from deploy.policy.servo import ServoConfig  # noqa: E402


@pytest.fixture(scope="module")
def regress_model(assets_dir: Path):
    return onnx.load(str(assets_dir / "regress_A_k4.onnx"))


def _metadata(model) -> dict:
    return json.loads({p.key: p.value for p in model.metadata_props}[METADATA_KEY])


def save_with_metadata(model, value: str | None, path: Path) -> Path:
    """A copy of ``model`` whose ``ivs`` metadata is ``value`` (None: removed)."""
    edited = type(model)()
    edited.CopyFrom(model)
    del edited.metadata_props[:]
    for p in model.metadata_props:
        if p.key != METADATA_KEY:
            edited.metadata_props.add(key=p.key, value=p.value)
    if value is not None:
        edited.metadata_props.add(key=METADATA_KEY, value=value)
    onnx.save(edited, str(path))
    return path


def test_the_committed_model_loads_within_the_limits(assets_dir: Path) -> None:
    ens = OnnxEnsemble(assets_dir / "regress_A_k4.onnx", warmup=0)
    assert ens.subtasks == SUBTASKS == ("pick", "place")
    assert ens.rate_hz <= MAX_RATE_HZ and ens.lambda_mm <= MAX_LAMBDA_MM
    assert MAX_SPEED_MM_S == MAX_RATE_HZ * MAX_LAMBDA_MM


@pytest.mark.parametrize(("name", "edit", "field"), MODEL_EDITS, ids=[e[0] for e in MODEL_EDITS])
def test_edited_metadata_is_refused_naming_the_field(
    regress_model, tmp_path: Path, name: str, edit, field: str
) -> None:
    path = save_with_metadata(
        regress_model, json.dumps(edit(_metadata(regress_model))), tmp_path / "m.onnx"
    )
    with pytest.raises(ModelContractError) as err:
        OnnxEnsemble(path, warmup=0)
    assert field in str(err.value) and str(path) in str(err.value)


def test_pace_refusals_name_the_limit(regress_model, tmp_path: Path) -> None:
    d = _metadata(regress_model)
    path = save_with_metadata(
        regress_model, json.dumps({**d, "rate_hz": 1000}), tmp_path / "a.onnx"
    )
    with pytest.raises(ModelContractError, match=r"'rate_hz' is 1000, outside .*1\.0\.\.30\.0"):
        OnnxEnsemble(path, warmup=0)
    path = save_with_metadata(
        regress_model, json.dumps({**d, "lambda_mm": 10}), tmp_path / "b.onnx"
    )
    with pytest.raises(ModelContractError, match=r"'lambda_mm' is 10, outside .*0\.05\.\.2\.0"):
        OnnxEnsemble(path, warmup=0)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (None, "no 'ivs' metadata"),
        ("{not json", "not valid JSON"),
        ("[" * 100000, "not valid JSON"),
        ("[1, 2]", "must be a JSON object"),
    ],
)
def test_missing_or_broken_metadata(regress_model, tmp_path: Path, value, message: str) -> None:
    path = save_with_metadata(regress_model, value, tmp_path / "m.onnx")
    with pytest.raises(ModelContractError, match=message):
        OnnxEnsemble(path, warmup=0)


def test_servo_settings_over_the_limits_are_refused() -> None:
    check_pace(ServoConfig(rate_hz=10.0, step_mm=1.0, speed_mm_s=10.0))
    with pytest.raises(ValueError, match="MAX_RATE_HZ"):
        check_pace(ServoConfig(rate_hz=100.0, step_mm=1.0, speed_mm_s=10.0))
    with pytest.raises(ValueError, match="MAX_SPEED_MM_S"):
        check_pace(ServoConfig(rate_hz=10.0, step_mm=1.0, speed_mm_s=1000.0))
    with pytest.raises(ValueError, match="MAX_LAMBDA_MM"):
        check_pace(ServoConfig(rate_hz=10.0, step_mm=5.0, max_step_mm=5.0, speed_mm_s=50.0))


# --- --model that is not a model file --------------------------------------------------------


def test_model_path_kinds(tmp_path: Path, assets_dir: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such file"):
        read_model_file(tmp_path / "missing.onnx")
    with pytest.raises(ModelFileError, match="is a directory, not a regular model file"):
        OnnxEnsemble(tmp_path)
    with pytest.raises(ModelFileError, match="is a character device"):
        OnnxEnsemble("/dev/zero")
    fifo = tmp_path / "pipe.onnx"
    os.mkfifo(fifo)
    with pytest.raises(ModelFileError, match="is a FIFO"):
        OnnxEnsemble(fifo)  # refused at once, not blocked waiting for a writer
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    with pytest.raises(ModelFileError, match="is empty"):
        OnnxEnsemble(empty)
    with pytest.raises(ModelFileError, match="over the 10 limit"):
        read_model_file(assets_dir / "regress_A_k4.onnx", max_bytes=10)
    link = tmp_path / "link.onnx"
    link.symlink_to(assets_dir / "regress_A_k4.onnx")
    assert read_model_file(link)[:2]  # a symlink to a regular file is fine


def test_unreadable_model(tmp_path: Path, assets_dir: Path, monkeypatch) -> None:
    """Whoever runs the test (root reads a mode-0 file): the open fails as it does for a user
    without read permission, and the error says so."""
    path = tmp_path / "m.onnx"
    shutil.copy(assets_dir / "regress_A_k4.onnx", path)
    path.chmod(0)
    real_open = os.open

    def no_permission(p, flags, *a, **k):
        if Path(os.fsdecode(p)) == path:
            raise PermissionError(13, "Permission denied", str(p))
        return real_open(p, flags, *a, **k)

    monkeypatch.setattr(os, "open", no_permission)
    with pytest.raises(ModelFileError, match="not readable"):
        OnnxEnsemble(path)


def test_train_and_deploy_agree_on_the_subtasks() -> None:
    pytest.importorskip("torch")
    from train.model import SUBTASKS as TRAIN_SUBTASKS

    assert tuple(TRAIN_SUBTASKS) == SUBTASKS
