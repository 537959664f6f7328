"""train/device.py and `fit --device`: device and precision resolution, the CUDA refusal, the
autocast and gradient-scaler branches of a step (run on the CPU), the CPU allocator setting."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import train.fit
from deploy.policy.preprocess import PreprocessConfig
from train.checkpoint import load_checkpoint, save_checkpoint
from train.cli import main
from train.device import (
    DeviceError,
    StepPrecision,
    keep_freed_memory,
    resolve_device,
    resolve_precision,
)
from train.fit import CHECKPOINT, FitConfig, fit
from train.model import ModelConfig
from train.tiny_store import write_tiny_store

TINY_PRE = PreprocessConfig(crop_size=32, radius_px=12.0)
TINY_MODEL = ModelConfig(members=2, crop_size=32, channels=(4, 8), first_stride=1, hidden=16)
TINY_ARGS = ["--crop-size", "32", "--radius-px", "12", "--channels", "4,8", "--hidden", "16"]
TINY_ARGS += ["--batch-size", "8", "--max-steps", "3", "--threads", "1", "--no-progress"]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_store(tmp_path_factory.mktemp("demos") / "tiny", episodes=8)


def tiny_cfg(store: Path, out: Path, **kw: object) -> FitConfig:
    base: dict[str, object] = {"epochs": 1, "batch_size": 8, "progress": False, "threads": 1}
    return FitConfig(
        data=str(store), out=str(out), model=TINY_MODEL, preprocess=TINY_PRE, **{**base, **kw}
    )  # type: ignore[arg-type]


def test_auto_picks_cuda_only_when_torch_sees_a_gpu(monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
    assert resolve_device("cuda") == torch.device("cuda")
    with pytest.raises(ValueError, match="device must be one of"):
        resolve_device("tpu")


def test_cuda_without_a_gpu_says_so(monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(DeviceError, match="no CUDA GPU available.*--device cpu"):
        resolve_device("cuda")


def test_fit_cli_refuses_cuda_without_a_gpu(store: Path, tmp_path: Path, monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    args = ["fit", "--data", str(store), "--out", str(tmp_path / "run"), "--device", "cuda"]
    assert main(args + TINY_ARGS) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ivs-train: error: ") and "no CUDA GPU" in err[0]
    assert not (tmp_path / "run").exists()  # refused before any work


def test_precision_auto_is_bf16_only_on_cpus_with_amx_and_mixed_on_cuda(monkeypatch) -> None:
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert resolve_precision("auto", cpu) == StepPrecision("fp32", None, False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert resolve_precision("auto", cpu) == StepPrecision("bf16", torch.bfloat16, False)
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported")  # an older or newer torch
    assert resolve_precision("auto", cpu) == StepPrecision("fp32", None, False)
    assert resolve_precision("bf16", cpu).autocast_dtype == torch.bfloat16
    with pytest.raises(DeviceError, match="fp16 needs CUDA"):
        resolve_precision("fp16", cpu)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    assert resolve_precision("auto", cuda) == StepPrecision("bf16", torch.bfloat16, False)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    assert resolve_precision("auto", cuda) == StepPrecision("fp16", torch.float16, True)
    assert resolve_precision("fp32", cuda).autocast_dtype is None
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("fp8", cpu)


def test_device_cpu_end_to_end_records_device_and_precision(store: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = ["fit", "--data", str(store), "--out", str(run), "--ensemble", "2", "--epochs", "1"]
    cmd = args + TINY_ARGS + ["--device", "cpu", "--precision", "fp32"]
    assert main(cmd + ["--json", str(tmp_path / "s.json")]) == 0
    assert json.loads((tmp_path / "s.json").read_text())["complete"] is True
    h = json.loads((run / "metrics.json").read_text())["history"][-1]
    assert (h["device"], h["precision"]) == ("cpu", "fp32")
    assert json.loads((run / "config.json").read_text())["device"] == "cpu"


def test_bf16_autocast_step_keeps_fp32_weights(store: Path, tmp_path: Path) -> None:
    res = fit(tiny_cfg(store, tmp_path / "bf16", precision="bf16"))
    assert res.complete and res.history[-1]["precision"] == "bf16"
    weights = load_file(str(tmp_path / "bf16" / CHECKPOINT))
    assert all(v.dtype in (torch.float32, torch.int64) for v in weights.values())
    model, _, _ = train.fit.load_run(tmp_path / "bf16")
    assert model.conv_w[0].dtype == torch.float32


def test_gradient_scaler_branch_saves_and_resumes_its_state(
    store: Path, tmp_path: Path, monkeypatch
) -> None:
    """The fp16 recipe (autocast + GradScaler) as CUDA runs it, here on the CPU."""
    fp16 = StepPrecision("fp16", torch.float16, True)
    monkeypatch.setattr(train.fit, "resolve_precision", lambda name, device: fp16)
    cfg = tiny_cfg(store, tmp_path / "fp16", epochs=2, max_steps_per_epoch=3)
    first = fit(replace(cfg, stop_after=1))
    _, meta = load_checkpoint(tmp_path / "fp16" / CHECKPOINT)
    assert first.history[-1]["precision"] == "fp16"
    assert meta["grad_scaler"]["scale"] > 0 and "growth_factor" in meta["grad_scaler"]
    rest = fit(cfg)
    assert rest.complete and [h["epoch"] for h in rest.history] == [1, 2]


def test_a_run_from_before_the_device_fields_resumes(store: Path, tmp_path: Path) -> None:
    cfg = tiny_cfg(store, tmp_path / "old", epochs=2)
    fit(replace(cfg, stop_after=1))
    ckpt = tmp_path / "old" / CHECKPOINT
    tensors, meta = load_checkpoint(ckpt)
    for key in ("device", "precision"):
        del meta["config"][key]
    save_checkpoint(ckpt, tensors, meta)
    assert fit(cfg).complete
    with pytest.raises(ValueError, match=r"fields \['precision'\]"):
        fit(replace(cfg, precision="bf16"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_keep_freed_memory_keeps_freed_blocks_for_reuse() -> None:
    """What it is for: a large block freed and allocated again comes back without page faults
    (it stayed in the heap) inside the block, and is mapped afresh (a fault a page) outside."""
    import resource

    n = 64 << 20

    def faults() -> int:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        x = torch.ones(n, dtype=torch.uint8)
        del x
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

    faults()
    outside = min(faults(), faults())
    with keep_freed_memory():
        faults()
        inside = min(faults(), faults())
    assert outside > (n >> 12) // 2, outside  # outside: about one fault per 4 KiB page
    assert inside < outside // 10, (inside, outside)


def test_keep_freed_memory_nests_and_large_blocks_still_work() -> None:
    with keep_freed_memory(), keep_freed_memory():
        x = torch.ones(64 << 20, dtype=torch.uint8)  # above glibc's largest mmap threshold
        assert int(x[-1]) == 1
        del x
    assert int(torch.ones(64 << 20, dtype=torch.uint8).sum()) == 64 << 20
