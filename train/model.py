"""The IVS ensemble: k CNN members evaluated together in one batched graph.

Each member (paper, "Training the Visual Feedback Policy") is a stack of convolution + max-pool
layers shared by both subtasks, followed by one dense head per subtask (pick, place) with
dropout that outputs a 2-D corrective action and a termination logit.

All k members run as *one* network: member ``i`` owns output channels ``[i*C, (i+1)*C)`` of
every convolution, and the convolutions after the first are grouped (``groups=k``) so members
never see each other's features. The first convolution is applied

* during training, to each member's own batch (drawn from its own trajectories) with that
  member's slice of the weights; the k outputs are joined along channels, which is what a
  ``groups=k`` convolution of the k images stacked along channels computes, without copying
  the images into that stack, and
* with ``groups=1`` to a single (N, 3, H, W) image at inference, which is the same weight
  tensor applied to the same image for all members at the cost of one convolution.

The dense heads are batched matrix products over (subtask, member). The input is the uint8
NHWC crop from ``deploy.policy.preprocess``; the per-channel normalisation fitted on training crops
lives in buffers, so the exported graph needs nothing else.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Ensemble", "ModelConfig", "SUBTASKS"]

SUBTASKS: tuple[str, ...] = ("pick", "place")
"""Subtask names in index order (the ONNX ``subtask`` input: 0 = pick, 1 = place)."""


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of every member of the ensemble."""

    members: int = 4  # k: number of ensemble members
    crop_size: int = 150  # input side S (must match the preprocessing crop)
    channels: tuple[int, ...] = (16, 32, 64, 64)  # output channels of each conv layer
    first_stride: int = 2  # stride of the first convolution (150 px -> 75 px)
    kernel: int = 3  # conv kernel size (odd); "same" padding
    hidden: int = 128  # width of each dense head
    dropout: float = 0.25  # dropout before the dense output layer (training only)

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if self.members < 1:
            raise ValueError(f"members must be >= 1, got {self.members}")
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"channels must be positive, got {self.channels}")
        if self.kernel < 1 or self.kernel % 2 == 0:
            raise ValueError(f"kernel must be odd, got {self.kernel}")
        if self.first_stride < 1 or self.hidden < 1 or not 0 <= self.dropout < 1:
            raise ValueError(f"bad first_stride/hidden/dropout in {self}")
        if self.feature_side() < 1:
            raise ValueError(f"crop_size {self.crop_size} too small for {len(self.channels)} pools")

    def feature_side(self) -> int:
        """Spatial side of the last feature map."""
        side = math.ceil(self.crop_size / self.first_stride)
        for _ in self.channels:
            side //= 2
        return side

    def features(self) -> int:
        """Flattened feature size per member."""
        return self.channels[-1] * self.feature_side() ** 2

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return cls(**{**d, "channels": tuple(d["channels"])})


class Ensemble(nn.Module):
    """k members in one module. See the module docstring for the layout."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        k, ks = cfg.members, cfg.kernel
        self.conv_w = nn.ParameterList()
        self.conv_b = nn.ParameterList()
        c_in = 3
        for c_out in cfg.channels:
            self.conv_w.append(nn.Parameter(torch.empty(k * c_out, c_in, ks, ks)))
            self.conv_b.append(nn.Parameter(torch.empty(k * c_out)))
            c_in = c_out
        s, f, h = len(SUBTASKS), cfg.features(), cfg.hidden
        self.w1 = nn.Parameter(torch.empty(s, k, f, h))
        self.b1 = nn.Parameter(torch.empty(s, k, 1, h))
        self.w2 = nn.Parameter(torch.empty(s, k, h, 3))
        self.b2 = nn.Parameter(torch.empty(s, k, 1, 3))
        self.register_buffer("mean", torch.full((3,), 127.5))
        self.register_buffer("std", torch.full((3,), 64.0))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """He-uniform weights per member (fan-in of one member), zero biases."""
        for w, b in zip(self.conv_w, self.conv_b, strict=True):
            fan_in = w.shape[1] * w.shape[2] * w.shape[3]
            nn.init.uniform_(w, -math.sqrt(6 / fan_in), math.sqrt(6 / fan_in))
            b.zero_()
        for w, b in ((self.w1, self.b1), (self.w2, self.b2)):
            fan_in = w.shape[2]
            gain = math.sqrt(6 / fan_in) if w is self.w1 else math.sqrt(1 / fan_in)
            nn.init.uniform_(w, -gain, gain)
            b.zero_()

    @torch.no_grad()
    def set_normalisation(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Per-channel (RGB) mean and std of the training crops, on the 0..255 scale."""
        self.mean.copy_(mean.reshape(3).float())
        self.std.copy_(std.reshape(3).float().clamp_min(1.0))

    def _normalise(self, x: torch.Tensor) -> torch.Tensor:
        """uint8 or float (B, H, W, 3) -> normalised float (B, 3, H, W), channels-last in memory."""
        x = (x.float() - self.mean) / self.std
        return x.permute(0, 3, 1, 2)  # a view: channels-last layout, which mkldnn prefers

    def _trunk(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W), one image for all members -> (K, N, F) features."""
        return self._trunk_rest(self._layer(x, 0, self.conv_w[0], self.conv_b[0], 1))

    def _layer(
        self, x: torch.Tensor, i: int, w: torch.Tensor, b: torch.Tensor, groups: int
    ) -> torch.Tensor:
        """Convolution ``i`` (weights ``w``, ``b``), then 2x2 max-pool and ReLU."""
        stride = self.cfg.first_stride if i == 0 else 1
        x = F.conv2d(x, w, b, stride=stride, padding=self.cfg.kernel // 2, groups=groups)
        return F.relu(F.max_pool2d(x, 2))  # = pool(relu(x)), on 4x fewer values

    def _trunk_rest(self, x: torch.Tensor) -> torch.Tensor:
        """Output of the first layer (B, K*C0, h, w) -> (K, B, F) features."""
        k = self.cfg.members
        for i in range(1, len(self.conv_w)):
            x = self._layer(x, i, self.conv_w[i], self.conv_b[i], k)
        x = x.reshape(x.shape[0], k, -1)
        return x.transpose(0, 1)

    def _heads(self, f: torch.Tensor, subtask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(K, B, F) features, subtask (K or 1, B) -> action (K, B, 2), logit (K, B)."""
        out = None
        for s in range(len(SUBTASKS)):
            h = F.relu(torch.matmul(f, self.w1[s]) + self.b1[s])
            h = F.dropout(h, self.cfg.dropout, self.training)
            o = torch.matmul(h, self.w2[s]) + self.b2[s]
            out = o if out is None else torch.where((subtask == s).unsqueeze(-1), o, out)
        assert out is not None
        return out[..., :2], out[..., 2]

    def forward_members(
        self, x: torch.Tensor, subtask: torch.Tensor, normalised: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Training path: member ``i`` sees its own images.

        The members' batches stay stacked along the batch axis (no copy into one channel
        stack): each member's first convolution runs on its own slice with its own slice of the
        weights, and the outputs are joined along channels for the grouped layers after it.
        The result equals the grouped formulation on the same weights (tests/train/test_fit.py).

        Args:
            x: uint8 or float (0..255) (K, B, S, S, 3) crops, one batch per member; with
                ``normalised``, already ``(x - mean) / std`` (``Augmenter.normalised``).
            subtask: int64 (K, B).

        Returns:
            action (K, B, 2) mm and termination logit (K, B).
        """
        k, b, h, w, c = x.shape
        # (x - mean) / std as one multiply-add over rows of w * c values (see Augmenter).
        if normalised:
            z = x.reshape(k * b, h, w, c)
        else:
            inv = self.std.reciprocal().repeat(w)
            z = torch.addcmul(-self.mean.repeat(w) * inv, x.reshape(k * b, h, w * c), inv)
        z = z.view(k * b, h, w, c).permute(0, 3, 1, 2)  # channels-last, as mkldnn prefers
        c0 = self.cfg.channels[0]
        w0, b0 = self.conv_w[0], self.conv_b[0]
        first = [
            self._layer(z[i * b : (i + 1) * b], 0, w0[i * c0 : (i + 1) * c0],
                        b0[i * c0 : (i + 1) * c0], 1)
            for i in range(k)
        ]  # fmt: skip
        f = self._trunk_rest(torch.cat(first, dim=1) if k > 1 else first[0])
        return self._heads(f, subtask)

    def forward(
        self, image: torch.Tensor, subtask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference path (what the ONNX file computes): every member sees the same images.

        Args:
            image: uint8 (N, S, S, 3) preprocessed crops.
            subtask: int64 (N,), 0 = pick, 1 = place.

        Returns:
            action float32 (K, N, 2) mm and p_term float32 (K, N) in [0, 1].
        """
        f = self._trunk(self._normalise(image))
        action, logit = self._heads(f, subtask.reshape(1, -1))
        return action, torch.sigmoid(logit)
