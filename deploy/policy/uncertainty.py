"""Ensemble disagreement and crop novelty: the safety signal of an exported ensemble.

Two scores per query, both numpy-only so the robot PC computes them without torch, and both the
one implementation that train/export.py fits thresholds with (docs/CONTRACTS.md, "uncertainty"):

- ``disagreement(actions, lambda_mm)``: the mean distance of the k member actions from their
  mean, in units of lambda, plus ``1 - R`` where R is the mean resultant length of the members'
  directions (1 when they all point the same way, 0 when they cancel). 0 for one member.
- ``ood(features, mean, cov_inv)``: the Mahalanobis distance of the crop's ``crop_features``
  (per-channel mean and std of the non-background pixels, and the non-background fraction) from
  the training crops' distribution.

A query is uncertain when its OOD score exceeds the subtask's OOD threshold, or when its
disagreement exceeds the subtask's disagreement threshold while the ensemble does not think it
is at the goal (mean termination probability below ``p_term_gate``): near the goal the members'
1 mm actions point along sub-millimetre jitter and disagree by nature, which is why the
disagreement threshold is fitted on non-terminal frames only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: Score names as they appear in the metadata.
DISAGREEMENT = "disagreement"
OOD = "ood"
#: Length of ``crop_features``.
N_FEATURES = 7


def disagreement(actions: np.ndarray, lambda_mm: float) -> float:
    """Disagreement of per-member actions (k, 2) mm; see the module docstring."""
    a = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
    if a.shape[0] < 2:
        return 0.0
    spread = float(np.linalg.norm(a - a.mean(axis=0), axis=1).mean()) / float(lambda_mm)
    n = np.linalg.norm(a, axis=1, keepdims=True)
    unit = np.where(n > 1e-12, a / np.maximum(n, 1e-12), 0.0)
    r = float(np.linalg.norm(unit.mean(axis=0)))
    return spread + (1.0 - min(1.0, r))


def disagreement_batch(actions: np.ndarray, lambda_mm: float) -> np.ndarray:
    """``disagreement`` of every frame of (k, N, 2) member actions -> (N,)."""
    a = np.asarray(actions, dtype=np.float64)
    return np.array([disagreement(a[:, i, :], lambda_mm) for i in range(a.shape[1])])


def crop_features(crop: np.ndarray, background: tuple[int, int, int] | np.ndarray) -> np.ndarray:
    """(7,) features of a preprocessed uint8 crop (H, W, 3): per-channel mean and std of the
    pixels that are not the background colour (0..1 scale), and their fraction of the crop."""
    px = np.asarray(crop).reshape(-1, 3)
    keep = np.any(px != np.asarray(background, dtype=px.dtype).reshape(1, 3), axis=1)
    fg = px[keep].astype(np.float64) / 255.0
    if fg.shape[0] == 0:
        return np.zeros(N_FEATURES)
    return np.concatenate([fg.mean(axis=0), fg.std(axis=0), [keep.mean()]])


def ood(features: np.ndarray, mean: np.ndarray, cov_inv: np.ndarray) -> float:
    """Mahalanobis distance of ``features`` from (mean, inverse covariance)."""
    d = np.asarray(features, dtype=np.float64) - mean
    return float(np.sqrt(max(0.0, float(d @ cov_inv @ d))))


@dataclass(frozen=True)
class SubtaskThresholds:
    """The fitted signal of one subtask."""

    disagreement: float  # flag above this (on ticks gated as not terminal)
    ood: float  # flag above this
    feature_mean: np.ndarray  # (N_FEATURES,) training crops' feature mean
    feature_cov_inv: np.ndarray  # (N_FEATURES, N_FEATURES) inverse of their covariance


@dataclass(frozen=True)
class Uncertainty:
    """The validated ``uncertainty`` block of a model's metadata (deploy/policy/onnx_policy.py)."""

    quantile: float
    p_term_gate: float
    background: tuple[int, int, int]
    subtasks: dict[str, SubtaskThresholds]
    raw: dict[str, Any]

    def score(
        self,
        subtask: str,
        crop: np.ndarray,
        actions: np.ndarray,
        p_term: np.ndarray,
        lambda_mm: float,
        use_disagreement: bool = True,
    ) -> tuple[float | None, float, bool]:
        """(disagreement or None when not used, ood, uncertain) of one query."""
        th = self.subtasks[subtask]
        o = ood(crop_features(crop, self.background), th.feature_mean, th.feature_cov_inv)
        flagged = o > th.ood
        dis = None
        if use_disagreement:
            dis = disagreement(actions, lambda_mm)
            gated = float(np.mean(p_term)) < self.p_term_gate
            flagged = flagged or (gated and dis > th.disagreement)
        return dis, o, bool(flagged)


def fit_feature_stats(features: np.ndarray, ridge: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Mean and regularised covariance (ridge times the mean variance added to the diagonal)
    of (N, N_FEATURES) features."""
    f = np.asarray(features, dtype=np.float64).reshape(-1, N_FEATURES)
    mean = f.mean(axis=0)
    cov = np.cov(f, rowvar=False) if len(f) > 1 else np.zeros((N_FEATURES, N_FEATURES))
    cov = np.atleast_2d(cov)
    scale = max(float(np.trace(cov)) / N_FEATURES, 1e-8)
    return mean, cov + np.eye(N_FEATURES) * ridge * scale + np.eye(N_FEATURES) * 1e-10
