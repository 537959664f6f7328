"""A run that did not finish, or whose head never trained or was never validated, does not
export unless told (``--allow-partial``, recorded in the model's metadata), and deploy refuses to
run a head the metadata says never trained."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from deploy.policy.onnx_policy import OnnxEnsemble
from deploy.policy.preprocess import PreprocessConfig
from deploy.trials.eval import refuse_untrained_heads
from train.cli import main
from train.export import PartialRunError, export
from train.fit import FitConfig, fit
from train.model import ModelConfig
from train.tiny_store import write_tiny_store

PRE = PreprocessConfig(crop_size=32, radius_px=12.0)
MODEL = ModelConfig(members=2, crop_size=32, channels=(4, 8), first_stride=1, hidden=16)


def _run(root: Path, name: str, *, episodes: int = 8, subtasks=("pick", "place"), **kw) -> Path:
    store = write_tiny_store(root / f"{name}-store", episodes=episodes, seed=3, subtasks=subtasks)
    cfg = FitConfig(
        data=str(store), out=str(root / name), model=MODEL, preprocess=PRE, epochs=kw.pop(
            "epochs", 1), batch_size=8, max_steps_per_epoch=2, progress=False, **kw,
    )  # fmt: skip
    fit(cfg)
    return root / name


def _meta(path: Path) -> dict:
    return json.loads({p.key: p.value for p in onnx.load(str(path)).metadata_props}["ivs"])


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("partial")
    return {
        "stopped": _run(root, "stopped", epochs=3, stop_after=1),
        "picks": _run(root, "picks", subtasks=("pick",)),
        "no_val": _run(root, "no_val", val_fraction=0.0),
    }


@pytest.mark.parametrize(
    "which, why",
    [("stopped", r"unfinished: 1 of 3 epochs"), ("picks", r"place head never trained"),
     ("no_val", r"never validated")],
)  # fmt: skip
def test_export_refuses_a_partial_run_and_writes_nothing(
    runs: dict[str, Path], tmp_path: Path, which: str, why: str
) -> None:
    out = tmp_path / "m.onnx"
    with pytest.raises(PartialRunError, match=why):
        export(runs[which], out, uncertainty_quantile=None)
    assert not out.exists()


def test_the_cli_refuses_a_stopped_run_with_one_line_and_exit_1(
    runs: dict[str, Path], tmp_path: Path, capsys
) -> None:
    out = tmp_path / "m.onnx"
    rc = main(["export", "--run", str(runs["stopped"]), "--out", str(out), "--no-uncertainty"])
    err = capsys.readouterr().err
    assert rc == 1 and "unfinished" in err and "--allow-partial" in err and not out.exists()


def test_allow_partial_exports_and_records_why(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "m.onnx"
    rc = main(["export", "--run", str(runs["stopped"]), "--out", str(out), "--no-uncertainty",
               "--allow-partial", "--reference-frames", "0"])  # fmt: skip
    assert rc == 0
    md = _meta(out)
    assert md["untrained_heads"] == [] and any("unfinished" in r for r in md["train"]["partial"])
    assert md["train"]["epochs_done"] == 1 and md["train"]["epochs"] == 3
    assert OnnxEnsemble(out, warmup=0).untrained_heads == frozenset()


def test_a_finished_run_records_no_partial_reason(tmp_path: Path) -> None:
    run = _run(tmp_path, "full")
    out = tmp_path / "m.onnx"
    md = export(run, out, reference_frames=0).metadata
    assert md["untrained_heads"] == [] and md["train"]["partial"] == []


def test_deploy_refuses_an_untrained_head(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "picks.onnx"
    export(runs["picks"], out, reference_frames=0, allow_partial=True)
    md = _meta(out)
    assert md["untrained_heads"] == ["place"] and "uncertainty" not in md
    pol = OnnxEnsemble(out)  # warm-up skips the untrained head
    assert pol.untrained_heads == frozenset({"place"})
    crop = np.zeros((*pol.input_size, 3), np.uint8)
    assert pol.query(crop, "pick").valid
    held = pol.query(crop, "place")
    assert not held.valid and not held.terminate and not held.mean_action.any()
    with pytest.raises(ValueError, match="place head.*never trained"):
        refuse_untrained_heads(pol)


def test_fit_warns_when_nothing_is_held_out(tmp_path: Path, caplog) -> None:
    with caplog.at_level("WARNING", logger="train.fit"):
        _run(tmp_path, "warned", val_fraction=0.0)
    msgs = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("no episode is held out for validation" in m for m in msgs), msgs
    caplog.clear()
    with caplog.at_level("WARNING", logger="train.fit"):
        _run(tmp_path, "held")
    assert not any("held out" in r.getMessage() for r in caplog.records)
