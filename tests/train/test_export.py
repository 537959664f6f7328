"""train/export.py: one ONNX file per contract, parity with torch, deploy-side compatibility."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from collect.store import DemoReader
from deploy.policy.preprocess import PreprocessConfig, preprocess
from train.cli import main
from train.export import ExportError, export
from train.fit import FitConfig, fit, load_run
from train.model import ModelConfig
from train.tiny_store import write_tiny_store

PRE = PreprocessConfig(crop_size=32, radius_px=12.0)
MODEL = ModelConfig(members=3, crop_size=32, channels=(4, 8), first_stride=1, hidden=16)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("export")
    store = write_tiny_store(root / "store", episodes=10, seed=5)
    cfg = FitConfig(
        data=str(store),
        out=str(root / "run"),
        model=MODEL,
        preprocess=PRE,
        epochs=1,
        batch_size=8,
        max_steps_per_epoch=3,
        progress=False,
    )
    fit(cfg)
    return store, root / "run"


@pytest.fixture(scope="module")
def onnx_path(run: tuple[Path, Path]) -> Path:
    _, run_dir = run
    out = run_dir.parent / "model.onnx"
    assert (
        main(["export", "--run", str(run_dir), "--out", str(out), "--reference-frames", "2"]) == 0
    )
    return out


def _meta(path: Path) -> dict:
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    return json.loads(props["ivs"])


def test_graph_signature_matches_the_contract(onnx_path: Path) -> None:
    model = onnx.load(str(onnx_path))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    ins = {i.name: i.type.tensor_type for i in model.graph.input}
    outs = {o.name: o.type.tensor_type for o in model.graph.output}
    assert list(ins) == ["image", "subtask"] and list(outs) == ["action", "p_term"]
    assert ins["image"].elem_type == onnx.TensorProto.UINT8
    assert ins["subtask"].elem_type == onnx.TensorProto.INT64
    assert outs["action"].elem_type == outs["p_term"].elem_type == onnx.TensorProto.FLOAT

    def dims(t: onnx.TypeProto.Tensor) -> list:
        return [d.dim_value or d.dim_param for d in t.shape.dim]

    assert dims(ins["image"]) == ["N", 32, 32, 3] and dims(ins["subtask"]) == ["N"]
    assert dims(outs["action"]) == [3, "N", 2] and dims(outs["p_term"]) == [3, "N"]


def test_metadata_describes_the_artifact(run: tuple[Path, Path], onnx_path: Path) -> None:
    store, _ = run
    md = _meta(onnx_path)
    assert md["format"] == "ivs-ensemble" and md["format_version"] == 1
    assert md["input"] == {
        "name": "image",
        "height": 32,
        "width": 32,
        "channels": 3,
        "dtype": "uint8",
        "layout": "NHWC",
    }
    assert md["subtasks"] == ["pick", "place"] and md["members"] == 3
    assert PreprocessConfig.from_dict(md["preprocess"]) == PRE
    assert (md["lambda_mm"], md["nu_mm"], md["omega"], md["kappa"]) == (1.0, 1.25, 0.7, 3)
    assert md["rate_hz"] == 10.0
    assert md["data_fingerprint"] == DemoReader(store).fingerprint()
    assert isinstance(md["git_rev"], str) and md["git_rev"]
    assert md["created"].endswith("Z")
    assert md["train"]["config"]["model"]["members"] == 3 and md["train"]["epochs_done"] == 1


def test_onnxruntime_matches_torch_on_validation_crops(
    run: tuple[Path, Path], onnx_path: Path
) -> None:
    store, run_dir = run
    model, cfg, meta = load_run(run_dir)
    reader = DemoReader(store)
    val = json.loads((run_dir / "split.json").read_text())["val"]
    crops, subs = [], []
    for i in val:
        ep = reader.episode(i)
        for rgb in ep.data["rgb"]:
            crops.append(preprocess(rgb, ep.meta["peg_px"], cfg.preprocess))
            subs.append(("pick", "place").index(ep.meta["subtask"]))
    image, subtask = np.stack(crops), np.array(subs, dtype=np.int64)
    assert len(set(subs)) == 2  # both heads are exercised
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    action, p_term = sess.run(None, {"image": image, "subtask": subtask})
    with torch.no_grad():
        a, p = model(torch.from_numpy(image), torch.from_numpy(subtask))
    assert action.shape == (3, len(image), 2) and p_term.shape == (3, len(image))
    assert np.abs(action - a.numpy()).max() <= 1e-4
    assert np.abs(p_term - p.numpy()).max() <= 1e-4
    assert ((p_term >= 0) & (p_term <= 1)).all()


def test_export_report_includes_the_reference_evaluator(
    run: tuple[Path, Path], tmp_path: Path
) -> None:
    _, run_dir = run
    rep = export(run_dir, tmp_path / "m.onnx", reference_frames=1)
    assert rep.ort_max_abs <= 1e-4
    assert rep.reference_max_abs is not None and rep.reference_max_abs <= 1e-4
    assert rep.parity_frames > 0 and (tmp_path / "m.onnx").stat().st_size == rep.size_bytes


def test_failed_parity_writes_nothing(run: tuple[Path, Path], tmp_path: Path) -> None:
    _, run_dir = run
    with pytest.raises(ExportError):
        export(run_dir, tmp_path / "bad.onnx", reference_frames=0, tol=-1.0)
    assert not (tmp_path / "bad.onnx").exists()


def test_train_and_deploy_preprocess_identically(run: tuple[Path, Path], onnx_path: Path) -> None:
    """Deploy rebuilds the preprocessing from the ONNX metadata alone; crops must be identical."""
    store, run_dir = run
    from train.dataset import load_demos

    _, cfg, _ = load_run(run_dir)
    data = load_demos(store, cfg.preprocess, progress=False)
    deploy_cfg = PreprocessConfig.from_dict(_meta(onnx_path)["preprocess"])
    reader = DemoReader(store)
    for pos, info in enumerate(data.episodes):
        ep = reader.episode(info["store_index"])
        frames = np.flatnonzero(data.episode == pos)
        for j, t in enumerate(frames):
            live = preprocess(ep.data["rgb"][j], ep.meta["peg_px"], deploy_cfg)
            assert np.array_equal(live, data.crops[t])


def test_deploy_loads_the_exported_file(onnx_path: Path) -> None:
    from deploy.policy import onnx_policy

    ens = onnx_policy.OnnxEnsemble(onnx_path)
    crop = np.zeros((32, 32, 3), np.uint8)
    out = ens.query(crop, "place")
    assert out.actions.shape == (3, 2) and out.p_term.shape == (3,) and out.valid


def test_uncertainty_block_is_fitted_on_held_out_episodes(
    run: tuple[Path, Path], onnx_path: Path
) -> None:
    from deploy.policy.onnx_policy import OnnxEnsemble

    store, run_dir = run
    md = _meta(onnx_path)
    u = md["uncertainty"]
    split = json.loads((run_dir / "split.json").read_text())
    assert u["version"] == 1 and u["quantile"] == 0.99 and u["members"] == 3
    assert u["fitted_on"]["val_episodes"] == len(split["val"])
    assert u["fitted_on"]["data_fingerprint"] == DemoReader(store).fingerprint()
    for name in ("pick", "place"):
        d = u["subtasks"][name]
        n = d["fit"]["val_nonterminal_frames"]
        assert d["fit"]["disagreement_basis"] == ("non-terminal" if n else "all (max)")
        assert d["fit"]["disagreement_flagged_fraction"] <= 0.01 + 1 / max(n, 1)
        assert d["disagreement_threshold"] >= 0 and d["ood_threshold"] >= 0
    pol = OnnxEnsemble(onnx_path, warmup=0)  # the deploy side reads and validates it
    assert pol.has_uncertainty
    th = pol.uncertainty_summary()["thresholds"]
    assert th["place"]["ood"] == u["subtasks"]["place"]["ood_threshold"]
    out = pol.query(np.zeros((32, 32, 3), np.uint8), "place")
    assert out.disagreement is not None and out.ood is not None and out.uncertain is not None


def test_export_without_uncertainty(run: tuple[Path, Path], tmp_path: Path) -> None:
    _, run_dir = run
    out = tmp_path / "plain.onnx"
    assert main(["export", "--run", str(run_dir), "--out", str(out), "--reference-frames", "0",
                 "--no-uncertainty"]) == 0  # fmt: skip
    assert "uncertainty" not in _meta(out)


def test_a_kappa_above_the_members_is_refused_not_capped(run: tuple[Path, Path], tmp_path) -> None:
    _, run_dir = run
    k = json.loads((run_dir / "config.json").read_text())["model"]["members"]
    with pytest.raises(ValueError, match=rf"--kappa {k + 1}: .*\({k}\)"):
        export(run_dir, tmp_path / "k.onnx", reference_frames=0, kappa=k + 1)
    assert not (tmp_path / "k.onnx").exists()
