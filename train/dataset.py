"""Training data: demos -> preprocessed crops + labels, trajectory-level splits, augmentation.

Demonstrations are read only through ``collect.store.DemoReader`` (see docs/CONTRACTS.md);
frames are preprocessed with ``deploy.policy.preprocess.preprocess``, the implementation the robot
uses on live frames, and labelled with :mod:`train.labels` from the encoder positions.

Splits are by trajectory, never by frame: a validation set of trajectories (stratified by
subtask) that no member sees, and for each ensemble member its own random draw of the remaining
training trajectories (the paper: each member trains on 150 of 180 trajectories per subtask).

An episode the reader refuses (its meta row out of range, a digest that does not match, a chunk
that cannot be decoded) is never trained on: `load_demos` stops naming it, or with ``skip_bad``
leaves it out and records its index and reason in ``DemoData.bad_episodes``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm import tqdm

from collect.schema import EpisodeError
from deploy.policy.preprocess import PreprocessConfig, preprocess
from train.labels import LAMBDA_MM, NU_MM, extract
from train.model import SUBTASKS

log = logging.getLogger(__name__)

NOISE_BANK = 1 << 23  # standard normal values in an Augmenter's noise bank (32 MiB)

__all__ = [
    "AugmentConfig",
    "Augmenter",
    "DemoData",
    "DemoSource",
    "Split",
    "load_demos",
    "open_store",
    "split_episodes",
]


class DemoSource(Protocol):
    """What train needs from a demo store: ``collect.store.DemoReader`` satisfies it."""

    def __len__(self) -> int: ...

    def episode(self, i: int) -> Any: ...

    def fingerprint(self) -> str: ...


def open_store(path: str | Path) -> DemoSource:
    """Open a demo store with the store's own reader (the only way train reads demos)."""
    from collect.store import DemoReader  # imported here: the splitting/augmentation need no zarr

    return DemoReader(path)


@dataclass
class DemoData:
    """All frames of the used episodes, preprocessed and labelled, in memory."""

    crops: np.ndarray  # uint8 (N, S, S, 3) preprocessed frames
    action: np.ndarray  # float32 (N, 2) action labels (mm)
    term: np.ndarray  # float32 (N,) termination labels
    moving: np.ndarray  # bool (N,) False where the action is zero by definition
    subtask: np.ndarray  # int64 (N,) index into SUBTASKS
    episode: np.ndarray  # int64 (N,) position of the frame's episode in ``episodes``
    episodes: list[dict[str, Any]] = field(default_factory=list)  # store index, subtask, peg, n
    fingerprint: str = ""  # the store's fingerprint of its committed content
    bad_episodes: list[dict[str, Any]] = field(default_factory=list)  # skipped: index, reason

    def __len__(self) -> int:
        return int(self.crops.shape[0])

    def frames_of(self, episodes: np.ndarray) -> np.ndarray:
        """Frame indices belonging to the given episode positions."""
        return np.flatnonzero(np.isin(self.episode, episodes))


def load_demos(
    source: str | Path | DemoSource,
    pre: PreprocessConfig,
    lam: float = LAMBDA_MM,
    nu: float = NU_MM,
    only_accepted: bool = True,
    progress: bool = True,
    skip_bad: bool = False,
) -> DemoData:
    """Read, preprocess and label every (accepted) episode of a demo store.

    An episode the reader refuses raises `EpisodeError` naming it, or with ``skip_bad`` is left
    out (logged, and listed in ``DemoData.bad_episodes``).
    """
    reader = open_store(source) if isinstance(source, (str, Path)) else source
    s = pre.crop_size
    crops, action, term, moving, subtask, episode = [], [], [], [], [], []
    episodes: list[dict[str, Any]] = []
    bad: list[dict[str, Any]] = []
    skipped = 0
    for i in tqdm(range(len(reader)), desc="load demos", unit="ep", disable=not progress):
        try:
            ep = reader.episode(i)
        except EpisodeError as e:
            if not skip_bad:
                raise EpisodeError(
                    e.index,
                    f"{e.reason}; not training on it (check the store with `ivs-collect verify`,"
                    " or leave bad episodes out with --skip-bad-episodes)",
                ) from e
            log.warning("leaving out episode %d: %s", e.index, e.reason)
            bad.append({"store_index": e.index, "reason": e.reason})
            continue
        meta, data = ep.meta, ep.data
        if only_accepted and not bool(meta.get("accepted", True)):
            skipped += 1
            continue
        name = str(meta["subtask"])
        if name not in SUBTASKS:
            raise ValueError(f"episode {i}: unknown subtask {name!r} (expected one of {SUBTASKS})")
        rgb, xy = data["rgb"], np.asarray(data["encoder_xy"], dtype=np.float64)
        n = int(rgb.shape[0])
        if n == 0:
            skipped += 1
            continue
        if xy.shape != (n, 2):
            raise ValueError(f"episode {i}: encoder_xy shape {xy.shape} != ({n}, 2)")
        center = np.asarray(meta["peg_px"], dtype=np.float64)
        out = np.empty((n, s, s, 3), dtype=np.uint8)
        for t in range(n):
            out[t] = preprocess(np.asarray(rgb[t]), center, pre)
        lab = extract(xy, lam, nu)
        pos = len(episodes)
        episodes.append({"store_index": i, "subtask": name, "peg": int(meta["peg"]), "n": n})
        crops.append(out)
        action.append(lab.action)
        term.append(lab.term)
        moving.append(lab.moving)
        subtask.append(np.full(n, SUBTASKS.index(name), dtype=np.int64))
        episode.append(np.full(n, pos, dtype=np.int64))
    if not episodes:
        raise ValueError("the demo store holds no usable episodes")
    data = DemoData(
        crops=np.concatenate(crops),
        action=np.concatenate(action),
        term=np.concatenate(term),
        moving=np.concatenate(moving),
        subtask=np.concatenate(subtask),
        episode=np.concatenate(episode),
        episodes=episodes,
        fingerprint=str(reader.fingerprint()),
        bad_episodes=bad,
    )
    log.info(
        "loaded %d episodes (%d skipped, %d bad left out), %d frames, %.0f%% terminal",
        len(episodes),
        skipped,
        len(bad),
        len(data),
        100 * float(data.term.mean()),
    )
    return data


@dataclass(frozen=True)
class Split:
    """Episode positions (into ``DemoData.episodes``) of the validation set and each member."""

    val: np.ndarray  # int64 episode positions no member trains on
    members: tuple[np.ndarray, ...]  # per member: its training episode positions

    def to_dict(self) -> dict[str, Any]:
        return {"val": self.val.tolist(), "members": [m.tolist() for m in self.members]}


def split_episodes(
    data: DemoData, members: int, val_fraction: float, member_fraction: float, seed: int
) -> Split:
    """Trajectory-level split, stratified by subtask.

    Per subtask, ``round(val_fraction * n)`` episodes go to validation (at least one when the
    subtask has two or more); each member then draws ``round(member_fraction * n_pool)``
    (at least one) of the remaining episodes without replacement, independently.
    """
    if not 0 <= val_fraction < 1 or not 0 < member_fraction <= 1:
        raise ValueError(f"bad fractions val={val_fraction} member={member_fraction}")
    rng = np.random.default_rng([seed, 7919])
    kinds = np.array([SUBTASKS.index(e["subtask"]) for e in data.episodes])
    val: list[np.ndarray] = []
    pools: list[np.ndarray] = []
    for s in range(len(SUBTASKS)):
        ids = rng.permutation(np.flatnonzero(kinds == s))
        if ids.size == 0:
            continue
        n_val = int(round(val_fraction * ids.size))
        if val_fraction > 0 and ids.size >= 2:
            n_val = max(n_val, 1)
        n_val = min(n_val, ids.size - 1)
        val.append(ids[:n_val])
        pools.append(ids[n_val:])
    draws = []
    for _ in range(members):
        mine = []
        for pool in pools:
            n = max(1, int(round(member_fraction * pool.size)))
            mine.append(np.sort(rng.choice(pool, size=n, replace=False)))
        draws.append(np.concatenate(mine).astype(np.int64))
    return Split(val=np.sort(np.concatenate(val)).astype(np.int64), members=tuple(draws))


@dataclass(frozen=True)
class AugmentConfig:
    """Photometric augmentation only: a geometric shift would change what a label means."""

    enabled: bool = True
    brightness: float = 0.2  # per image gain in [1 - b, 1 + b]
    contrast: float = 0.2  # per image contrast about the image mean in [1 - c, 1 + c]
    channel: float = 0.08  # per channel gain in [1 - g, 1 + g] (colour cast)
    offset: float = 10.0  # per image additive shift in [-o, o] (0..255 scale)
    noise: float = 4.0  # Gaussian pixel noise, sigma drawn per image in [0, noise]


class Augmenter:
    """Photometric augmentation of uint8 crops (..., S, S, 3) -> float32 in [0, 255].

    Per image: contrast about the image mean, brightness, a per-channel gain, an additive shift
    and Gaussian pixel noise of a per-image sigma, clamped to [0, 255]. Pixels that are exactly
    the background colour (padding, colour-cropped) stay untouched, as they are at deploy time.

    The noise is read from a bank of standard normal values drawn once (at the first call, from
    ``gen``): each image adds ``sigma`` times a window of the bank that starts at a random
    offset. Drawing fresh Gaussian noise for every pixel of every step cost more than all the
    rest of the augmentation together; a window of a bank much larger than one image is, to the
    network, noise of the same distribution. Make one per epoch (``fit`` does) so a resumed run
    draws exactly what an uninterrupted one would have.
    """

    def __init__(
        self,
        cfg: AugmentConfig,
        background: tuple[int, int, int],
        gen: torch.Generator,
        bank_size: int = NOISE_BANK,
    ) -> None:
        self.cfg, self.gen, self.bank_size = cfg, gen, bank_size
        self.background = tuple(int(v) for v in background)
        self._bank: torch.Tensor | None = None

    def _u(self, lead: torch.Size, *shape: int, r: float, device: torch.device) -> torch.Tensor:
        return (torch.rand(*lead, *shape, generator=self.gen, device=device) * 2 - 1) * r

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """uint8 (..., S, S, 3) -> augmented float32 on the 0..255 scale."""
        return self.normalised(x, torch.zeros(3), torch.ones(3))

    def normalised(
        self,
        x: torch.Tensor,
        mean: torch.Tensor,
        std: torch.Tensor,
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        """Augment and normalise in one chain: ``(augment(x) - mean) / std`` per channel.

        The arithmetic is fp32 whatever ``dtype``; a lower ``dtype`` (bf16 for a bf16-autocast
        step) only rounds the result as it is stored, exactly as autocast would round the fp32
        result at the first convolution, so the step sees the same values with half the memory
        traffic after the multiply-add.

        The normalisation is folded into the multiply-add, the clamp to [0, 255] becomes a clamp
        to the per-channel images of 0 and 255, and background pixels are set to the
        normalised background colour, so the training step makes one pass less over the batch
        than augmenting and then normalising (the network's own normalisation, for uint8
        input, is the same affine map).
        """
        cfg = self.cfg
        lead, (h, w, c) = x.shape[:-3], x.shape[-3:]
        dev = x.device
        inv = std.to(dev, torch.float32).reshape(c).reciprocal()
        mu = mean.to(dev, torch.float32).reshape(c)
        # Per-channel constants repeated along a row, so that every operand is contiguous over
        # w * c values (a broadcast over the 3 channels alone runs an unvectorised inner loop).
        row = (1, w * c)
        lo = (-mu * inv).repeat(w).view(row)
        hi = ((255 - mu) * inv).repeat(w).view(row)
        bg = (torch.tensor(self.background, dtype=torch.float32, device=dev) - mu) * inv
        bg = bg.repeat(w).view(row)
        xr = x.reshape(*lead, h, w * c)
        if not cfg.enabled:
            return torch.addcmul(lo, xr, inv.repeat(w).view(row)).view(x.shape).to(dtype)
        if self.background == (0, 0, 0):  # the default: one reduction instead of eq + all
            keep = x.amax(dim=-1, keepdim=True) == 0
        else:
            keep = (x == torch.tensor(self.background, dtype=x.dtype, device=dev)).all(-1, True)
        keep = keep.expand(x.shape).reshape(xr.shape)  # contiguous, as the rows are
        n = h * w * c
        mean_x = x.reshape(*lead, n).sum(-1, dtype=torch.float32).div_(n).view(*lead, 1, 1, 1)
        contrast = 1 + self._u(lead, 1, 1, 1, r=cfg.contrast, device=dev)
        gain = (1 + self._u(lead, 1, 1, 1, r=cfg.brightness, device=dev)) * (
            1 + self._u(lead, 1, 1, c, r=cfg.channel, device=dev)
        )
        offset = self._u(lead, 1, 1, 1, r=cfg.offset, device=dev)
        # ((x - m) * contrast + m) * gain + offset, then (. - mean) / std: one multiply-add.
        scale = (contrast * gain * inv).expand(*lead, 1, w, c).reshape(*lead, 1, w * c)
        shift = ((mean_x * (1 - contrast) * gain + offset - mu) * inv).expand(*lead, 1, w, c)
        y = torch.addcmul(shift.reshape(*lead, 1, w * c), xr, scale)
        if cfg.noise > 0:
            sigma = torch.rand(*lead, 1, generator=self.gen, device=dev) * cfg.noise
            # per-channel noise scale: sigma / std_c, applied as sigma * inv_c on each row
            self._add_noise(y.view(-1, h, w * c), sigma.view(-1).tolist(), inv.repeat(w))
        if dtype == torch.float32:
            return torch.where(keep, bg, torch.clamp_(y, lo, hi)).view(x.shape)
        z = torch.clamp(y, lo, hi, out=torch.empty(y.shape, dtype=dtype, device=dev))
        return torch.where(keep, bg.to(dtype), z, out=z).view(x.shape)

    def _add_noise(self, rows: torch.Tensor, sigma: list[float], inv_row: torch.Tensor) -> None:
        """Add ``sigma`` times a bank window, scaled per channel by ``inv_row``, to each image."""
        _, h, wc = rows.shape
        n = h * wc
        if self._bank is None or self._bank.shape[0] < n or self._bank.device != rows.device:
            size = max(self.bank_size, n)
            self._bank = torch.randn(size, generator=self.gen, device=rows.device)
        hi = self._bank.shape[0] - n + 1
        starts = torch.randint(0, hi, (len(sigma),), generator=self.gen, device=rows.device)
        unit = bool(torch.all(inv_row == 1))
        for img, s, a in zip(rows, sigma, starts.tolist(), strict=True):
            window = self._bank[a : a + n].view(h, wc)
            if unit:
                img.add_(window, alpha=s)
            else:
                img.addcmul_(window, inv_row, value=s)
