"""train: dataset, splits, augmentation, the batched ensemble and fit() through the real CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from collect.store import DemoReader
from deploy.policy.preprocess import PreprocessConfig, preprocess
from train.cli import main
from train.dataset import AugmentConfig, Augmenter, DemoData, load_demos, split_episodes
from train.fit import CHECKPOINT, FitConfig, fit, load_run
from train.labels import extract
from train.model import Ensemble, ModelConfig
from train.tiny_store import write_tiny_store

TINY_PRE = PreprocessConfig(crop_size=32, radius_px=12.0)
TINY_MODEL = ModelConfig(members=2, crop_size=32, channels=(4, 8), first_stride=1, hidden=16)
TINY_ARGS = ["--crop-size", "32", "--radius-px", "12", "--channels", "4,8", "--hidden", "16"]
TINY_ARGS += ["--first-stride", "1", "--batch-size", "8", "--no-progress"]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_store(tmp_path_factory.mktemp("demos") / "tiny", episodes=12)


def tiny_cfg(store: Path, out: Path, **kw: object) -> FitConfig:
    base: dict[str, object] = {"epochs": 2, "batch_size": 8, "progress": False}
    return FitConfig(
        data=str(store), out=str(out), model=TINY_MODEL, preprocess=TINY_PRE, **{**base, **kw}
    )  # type: ignore[arg-type]


# -- data -----------------------------------------------------------------------------------


def test_load_demos_preprocesses_and_labels_through_the_reader(store: Path) -> None:
    data = load_demos(store, TINY_PRE, progress=False)
    reader = DemoReader(store)
    assert data.fingerprint == reader.fingerprint()
    assert len(data.episodes) == len(reader) == 12
    for pos, info in enumerate(data.episodes):
        ep = reader.episode(info["store_index"])
        frames = np.flatnonzero(data.episode == pos)
        assert len(frames) == ep.data["rgb"].shape[0]
        # Train-side crops are exactly what deploy's preprocess makes of the recorded frames.
        for j, t in enumerate(frames):
            assert np.array_equal(
                data.crops[t], preprocess(ep.data["rgb"][j], ep.meta["peg_px"], TINY_PRE)
            )
        lab = extract(ep.data["encoder_xy"])
        assert np.array_equal(data.action[frames], lab.action)
        assert np.array_equal(data.term[frames], lab.term)
        assert (data.subtask[frames] == ("pick", "place").index(ep.meta["subtask"])).all()


def _fake_data(n_pick: int, n_place: int, frames: int = 3) -> DemoData:
    eps = [{"subtask": "pick"}] * n_pick + [{"subtask": "place"}] * n_place
    n = len(eps) * frames
    episode = np.repeat(np.arange(len(eps)), frames)
    return DemoData(
        crops=np.zeros((n, 4, 4, 3), np.uint8),
        action=np.zeros((n, 2), np.float32),
        term=np.zeros(n, np.float32),
        moving=np.ones(n, bool),
        subtask=np.array([0 if eps[e]["subtask"] == "pick" else 1 for e in episode]),
        episode=episode,
        episodes=[{**e, "store_index": i} for i, e in enumerate(eps)],
    )


def test_split_is_by_trajectory_and_each_member_draws_its_own() -> None:
    data = _fake_data(180, 180)
    split = split_episodes(data, members=4, val_fraction=1 / 6, member_fraction=5 / 6, seed=3)
    kinds = np.array([e["subtask"] for e in data.episodes])
    assert (kinds[split.val] == "pick").sum() == 30 and (kinds[split.val] == "place").sum() == 30
    for m in split.members:
        assert len(np.intersect1d(m, split.val)) == 0  # never trains on held-out trajectories
        assert len(m) == 2 * 125 and len(np.unique(m)) == len(m)
        # No frame of a validation trajectory is among a member's frames.
        assert not np.isin(data.frames_of(m), data.frames_of(split.val)).any()
    assert len({tuple(m) for m in split.members}) == 4  # independent draws
    again = split_episodes(data, members=4, val_fraction=1 / 6, member_fraction=5 / 6, seed=3)
    assert np.array_equal(again.val, split.val)


def test_split_handles_tiny_sets() -> None:
    split = split_episodes(_fake_data(2, 1), 3, 0.5, 0.5, seed=0)
    assert len(split.val) == 1  # one pick held out; the lone place episode trains
    assert all(len(m) == 2 for m in split.members)


def test_augmentation_is_one_multiply_add_of_the_drawn_factors() -> None:
    """Without noise the output is ((x - mean) * contrast + mean) * gain + offset, clamped, with
    the factors drawn in this order from the generator."""
    cfg = AugmentConfig(noise=0.0)
    x = torch.randint(1, 255, (2, 3, 8, 8, 3), dtype=torch.uint8)
    y = Augmenter(cfg, (0, 0, 0), torch.Generator().manual_seed(4))(x)
    g = torch.Generator().manual_seed(4)

    def u(*shape: int, r: float) -> torch.Tensor:
        return (torch.rand(2, 3, *shape, generator=g) * 2 - 1) * r

    xf = x.float()
    mean = xf.mean(dim=(-3, -2, -1), keepdim=True)
    want = (xf - mean) * (1 + u(1, 1, 1, r=cfg.contrast)) + mean
    want = want * (1 + u(1, 1, 1, r=cfg.brightness)) * (1 + u(1, 1, 3, r=cfg.channel))
    want = (want + u(1, 1, 1, r=cfg.offset)).clamp(0, 255)
    assert torch.allclose(y, want, atol=1e-3)


@pytest.mark.parametrize("background", [(0, 0, 0), (7, 7, 7), (0, 5, 9)])
def test_augmentation_noise_is_seeded_and_spares_any_background(background) -> None:
    x = torch.randint(0, 255, (4, 16, 16, 3), dtype=torch.uint8)
    x[:, :5] = torch.tensor(background, dtype=torch.uint8)
    x[:, 5, :, 0] = background[0]  # one channel at the background value: not background
    ys = [Augmenter(AugmentConfig(), background, torch.Generator().manual_seed(1))(x)
          for _ in range(2)]  # fmt: skip
    assert torch.equal(ys[0], ys[1])
    assert torch.equal(ys[0][:, :5], x[:, :5].float())
    assert not torch.equal(ys[0][:, 5:], x[:, 5:].float())
    # Each image draws its own window of the noise bank.
    noise = ys[0] - Augmenter(AugmentConfig(noise=0.0), background, torch.Generator())(x)
    assert not torch.allclose(noise[0, 6:], noise[1, 6:], atol=0.5)


@pytest.mark.parametrize("background", [(0, 0, 0), (0, 5, 9)])
@pytest.mark.parametrize("enabled", [True, False])
def test_normalised_augmentation_equals_augmenting_then_normalising(background, enabled) -> None:
    """The training step's fused chain is the augmentation followed by the network's own
    per-channel normalisation, background pixels included."""
    x = torch.randint(0, 255, (2, 3, 12, 12, 3), dtype=torch.uint8)
    x[:, :, :3] = torch.tensor(background, dtype=torch.uint8)
    mean, std = torch.tensor([90.0, 60.0, 40.0]), torch.tensor([50.0, 40.0, 30.0])
    cfg = AugmentConfig(enabled=enabled)
    y = Augmenter(cfg, background, torch.Generator().manual_seed(3))(x)
    z = Augmenter(cfg, background, torch.Generator().manual_seed(3)).normalised(x, mean, std)
    assert z.shape == x.shape and z.dtype == torch.float32
    assert torch.allclose(z, (y - mean) / std, atol=1e-4)
    assert torch.allclose(z[:, :, :3], (torch.tensor(background).float() - mean) / std)


def test_augmentation_is_photometric_and_keeps_background() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randint(1, 255, (2, 3, 8, 8, 3), dtype=torch.uint8)
    x[:, :, :2] = 0  # background rows
    y = Augmenter(AugmentConfig(), (0, 0, 0), g)(x)
    assert y.shape == x.shape and y.dtype == torch.float32
    assert float(y.min()) >= 0 and float(y.max()) <= 255
    assert torch.equal(y[:, :, :2], x[:, :, :2].float())
    assert not torch.equal(y[:, :, 2:], x[:, :, 2:].float())
    off = Augmenter(AugmentConfig(enabled=False), (0, 0, 0), g)(x)
    assert torch.equal(off, x.float())


# -- model ----------------------------------------------------------------------------------


def test_batched_members_are_independent_networks() -> None:
    torch.manual_seed(0)
    model = Ensemble(replace(TINY_MODEL, members=3)).eval()
    img = torch.randint(0, 256, (5, 32, 32, 3), dtype=torch.uint8)
    sub = torch.tensor([0, 1, 0, 1, 1])
    with torch.no_grad():
        a, p = model(img, sub)
        # Training path with the same batch for every member equals the inference path.
        a2, logit = model.forward_members(img.expand(3, *img.shape), sub.expand(3, -1))
        assert torch.allclose(a, a2, atol=1e-5) and torch.allclose(p, torch.sigmoid(logit))
        assert a.shape == (3, 5, 2) and p.shape == (3, 5)
        # Changing member 2's weights leaves members 0 and 1 untouched.
        for w in model.conv_w:
            w[2 * (w.shape[0] // 3) :] += 1.0
        model.w1[:, 2] += 1.0
        b, q = model(img, sub)
    assert torch.equal(b[:2], a[:2]) and torch.equal(q[:2], p[:2])
    assert not torch.equal(b[2], a[2])
    # Member i's loss gives no gradient to member j's weights.
    model.train()
    x = torch.randint(0, 256, (3, 4, 32, 32, 3), dtype=torch.uint8)
    act, _ = model.forward_members(x, torch.zeros(3, 4, dtype=torch.int64))
    act[0].sum().backward()
    grad = model.w1.grad
    assert grad is not None and grad[:, 1:].abs().max() == 0 and grad[0, 0].abs().max() > 0


def _grouped_members(
    model: Ensemble, x: torch.Tensor, subtask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The training path as it was first written: the k images stacked along channels and one
    ``groups=k`` first convolution (what forward_members must equal)."""
    k, b, h, w, c = x.shape
    z = x.permute(1, 2, 3, 0, 4).reshape(b, h, w, k * c).float()
    z = ((z - model.mean.repeat(k)) / model.std.repeat(k)).permute(0, 3, 1, 2)
    cfg = model.cfg
    z = F.conv2d(z, model.conv_w[0], model.conv_b[0], stride=cfg.first_stride,
                 padding=cfg.kernel // 2, groups=k)  # fmt: skip
    return model._heads(model._trunk_rest(F.relu(F.max_pool2d(z, 2))), subtask)


@pytest.mark.parametrize("members", [1, 3])
def test_members_along_the_batch_equal_the_grouped_formulation(members: int) -> None:
    torch.manual_seed(2)
    model = Ensemble(replace(TINY_MODEL, members=members, dropout=0.0))
    model.set_normalisation(torch.tensor([90.0, 60.0, 40.0]), torch.tensor([50.0, 40.0, 30.0]))
    x = torch.rand(members, 5, 32, 32, 3) * 255
    sub = torch.randint(0, 2, (members, 5))
    got = model.forward_members(x, sub)
    (got[0].sum() + got[1].sum()).backward()
    grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    want = _grouped_members(model, x, sub)
    (want[0].sum() + want[1].sum()).backward()
    for g, w in zip(got, want, strict=True):
        assert torch.allclose(g, w, atol=1e-5)
    for g, p in zip(grads, model.parameters(), strict=True):
        assert torch.allclose(g, p.grad, rtol=1e-4, atol=1e-5)


def test_subtask_selects_the_head() -> None:
    torch.manual_seed(1)
    model = Ensemble(TINY_MODEL).eval()
    img = torch.randint(0, 256, (1, 32, 32, 3), dtype=torch.uint8).expand(2, -1, -1, -1)
    with torch.no_grad():
        a, _ = model(img.contiguous(), torch.tensor([0, 1]))
    assert not torch.allclose(a[:, 0], a[:, 1])


# -- fit --------------------------------------------------------------------------------------


def test_fit_cli_writes_a_complete_run(store: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    args = ["fit", "--data", str(store), "--out", str(run), "--ensemble", "2", "--epochs", "2"]
    assert main(args + TINY_ARGS + ["--json", "-"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["complete"] is True
    for name in ("config.json", "split.json", CHECKPOINT, "metrics.json", "curves.png"):
        assert (run / name).stat().st_size > 0, name
    metrics = json.loads((run / "metrics.json").read_text())
    assert len(metrics["history"]) == 2 and metrics["complete"]
    val = metrics["history"][-1]["val"]
    assert len(val["members"]) == 2 and val["kappa"] == 2 and val["omega"] == 0.7
    for key in ("angle_mean_deg", "precision", "recall"):
        assert key in val["ensemble"] and key in val["members"][0]
    split = json.loads((run / "split.json").read_text())
    assert not set(split["val"]) & set(split["members"][0])
    sample = load_file(str(run / "val_sample.safetensors"))
    assert sample["image"].dtype == torch.uint8 and sample["image"].shape[1:] == (32, 32, 3)
    model, cfg, meta = load_run(run)
    assert cfg.members == 2 and meta["epoch"] == 2
    # Normalisation fitted on training crops travels inside the model.
    assert not torch.allclose(model.mean, torch.full((3,), 127.5))


def test_resume_continues_exactly(store: Path, tmp_path: Path) -> None:
    whole = fit(tiny_cfg(store, tmp_path / "whole", epochs=3, threads=1))
    part = tiny_cfg(store, tmp_path / "part", epochs=3, threads=1)
    first = fit(replace(part, stop_after=1))
    assert not first.complete and len(first.history) == 1
    rest = fit(part)
    assert rest.complete and [h["epoch"] for h in rest.history] == [1, 2, 3]
    w1 = load_file(str(tmp_path / "whole" / CHECKPOINT))
    w2 = load_file(str(tmp_path / "part" / CHECKPOINT))
    assert w1.keys() == w2.keys()
    for k in w1:
        assert torch.equal(w1[k], w2[k]), k
    assert whole.history[-1]["train_loss"] == rest.history[-1]["train_loss"]


def test_resume_refuses_a_different_config(store: Path, tmp_path: Path) -> None:
    fit(tiny_cfg(store, tmp_path / "r", epochs=1))
    with pytest.raises(ValueError, match="lr"):
        fit(tiny_cfg(store, tmp_path / "r", epochs=1, lr=5e-4))
    with pytest.raises(FileExistsError):
        fit(tiny_cfg(store, tmp_path / "r", epochs=1, resume=False))


def test_label_lengths_come_from_the_command_line_and_are_checked() -> None:
    from train.cli import _parser, build_fit_config

    a = _parser().parse_args(["fit", "--data", "s", "--out", "r", "--nu", "1.2"])
    cfg = build_fit_config(a)
    assert (cfg.nu_mm, cfg.lambda_mm) == (1.2, FitConfig.lambda_mm)
    a = _parser().parse_args(["fit", "--data", "s", "--out", "r", "--lambda", "0.8"])
    assert build_fit_config(a).lambda_mm == 0.8
    for bad in ({"nu_mm": -0.1}, {"lambda_mm": 0.0}, {"nu_mm": float("nan")}):
        with pytest.raises(ValueError, match="nu_mm"):
            FitConfig(data="s", out="r", **bad)


def test_a_few_steps_reduce_the_loss(store: Path, tmp_path: Path) -> None:
    cfg = tiny_cfg(store, tmp_path / "learn", epochs=6, lr=3e-3, augment=AugmentConfig(False))
    res = fit(cfg)
    losses = [float(np.mean(h["train_loss"])) for h in res.history]
    assert losses[-1] < losses[0]


def test_bf16_step_rounds_its_input_exactly_as_autocast_would() -> None:
    """The bf16 step stores the augmented batch in bf16; the gradients equal those of feeding the
    fp32 batch to the autocast region (where the first convolution would round it)."""
    from train.device import StepPrecision
    from train.fit import Learner, TrainTensors

    rng = np.random.default_rng(0)
    n, s = 24, TINY_MODEL.crop_size
    crops = rng.integers(0, 256, (n, s, s, 3), dtype=np.uint8)
    crops[:, :4] = 0  # background rows
    data = DemoData(crops=crops, action=rng.normal(size=(n, 2)).astype(np.float32),
                    term=(rng.random(n) < 0.3).astype(np.float32), moving=np.ones(n, bool),
                    subtask=rng.integers(0, 2, n).astype(np.int64),
                    episode=np.zeros(n, np.int64))  # fmt: skip
    t = TrainTensors(data, torch.device("cpu"))
    idx = rng.integers(0, n, (TINY_MODEL.members, 6))
    bf16 = StepPrecision("bf16", torch.bfloat16, False)
    torch.manual_seed(1)
    model = Ensemble(replace(TINY_MODEL, dropout=0.0))
    model.set_normalisation(torch.tensor([90.0, 60.0, 40.0]), torch.tensor([50.0, 40.0, 30.0]))
    opt = torch.optim.SGD(model.parameters(), lr=0.0)
    learner = Learner(model, opt, torch.amp.GradScaler("cpu", enabled=False), bf16, t)
    learner.step(Augmenter(AugmentConfig(), (0, 0, 0), torch.Generator().manual_seed(5)), idx, 1.0)
    got = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    aug = Augmenter(AugmentConfig(), (0, 0, 0), torch.Generator().manual_seed(5))
    x = aug.normalised(t.crops[torch.from_numpy(idx)], model.mean, model.std)  # fp32
    assert x.dtype == torch.float32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        a, logit = model.forward_members(x, t.subtask[torch.from_numpy(idx)], normalised=True)
    a, logit = a.float(), logit.float()
    ti = torch.from_numpy(idx)
    mse = (a - t.action[ti]).pow(2).sum(-1).mean(1)
    bce = F.binary_cross_entropy_with_logits(logit, t.term[ti], reduction="none").mean(1)
    (mse + bce).sum().backward()
    for g, p in zip(got, model.parameters(), strict=True):
        assert torch.equal(g, p.grad)
