"""Validation metrics per ensemble member and for the ensemble queried as in the paper.

* Action: angle (degrees) between the predicted and the labelled corrective direction, over
  frames whose label is a real direction (``moving``), and separately over those farther than
  nu from the end (``angle_far_*``: near the end a 1 mm label may point along sub-millimetre
  jitter). The ensemble's action is the mean of the members' actions.
* Termination: precision and recall of "terminate" against the label phi. A member says
  terminate when its probability is at least omega; the ensemble when at least kappa members do
  (paper: omega = 0.7, kappa = 3). With fewer than kappa members, kappa = k is used.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["angle_error_deg", "binary_scores", "ensemble_terminate", "evaluate", "fit_uncertainty"]


def angle_error_deg(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Unsigned angle in degrees between 2-D vectors ``pred`` and ``target`` (..., 2)."""
    pred = np.asarray(pred, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    dot = (pred * target).sum(-1)
    cross = pred[..., 0] * target[..., 1] - pred[..., 1] * target[..., 0]
    return np.degrees(np.abs(np.arctan2(cross, dot)))


def binary_scores(pred: np.ndarray, label: np.ndarray) -> dict[str, Any]:
    """Precision, recall, F1, accuracy and counts; undefined ratios are None."""
    pred, label = np.asarray(pred, bool), np.asarray(label, bool)
    tp = int(np.sum(pred & label))
    fp = int(np.sum(pred & ~label))
    fn = int(np.sum(~pred & label))
    tn = int(np.sum(~pred & ~label))
    precision = tp / (tp + fp) if tp + fp else None
    recall = tp / (tp + fn) if tp + fn else None
    f1 = (
        2 * precision * recall / (precision + recall)
        if precision is not None and recall is not None and precision + recall > 0
        else None
    )
    n = tp + fp + fn + tn
    return {
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "accuracy": (tp + tn) / n if n else None,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
    }


def ensemble_terminate(p_term: np.ndarray, omega: float, kappa: int) -> np.ndarray:
    """(K, N) member probabilities -> (N,) bool: at least min(kappa, K) members reach omega."""
    k = p_term.shape[0]
    return (p_term >= omega).sum(axis=0) >= min(kappa, k)


def _action_stats(
    pred: np.ndarray, target: np.ndarray, moving: np.ndarray, term: np.ndarray
) -> dict[str, Any]:
    err = angle_error_deg(pred, target)
    mse = float(np.mean(np.sum((pred - target) ** 2, axis=-1))) if len(pred) else None
    far = err[moving & ~term]  # farther than nu from the end: where the direction matters most
    err = err[moving]
    return {
        "angle_mean_deg": float(err.mean()) if err.size else None,
        "angle_median_deg": float(np.median(err)) if err.size else None,
        "angle_within_30deg": float(np.mean(err <= 30.0)) if err.size else None,
        "angle_far_mean_deg": float(far.mean()) if far.size else None,
        "angle_far_median_deg": float(np.median(far)) if far.size else None,
        "action_mse": mse,
    }


def evaluate(
    action: np.ndarray,
    p_term: np.ndarray,
    labels_action: np.ndarray,
    labels_term: np.ndarray,
    moving: np.ndarray,
    subtask: np.ndarray,
    omega: float,
    kappa: int,
    subtask_names: tuple[str, ...] = ("pick", "place"),
) -> dict[str, Any]:
    """All validation metrics.

    Args:
        action: (K, N, 2) predicted actions; p_term: (K, N) termination probabilities.
        labels_action, labels_term, moving, subtask: (N, 2), (N,), (N,), (N,) labels.
    """
    k = action.shape[0]
    term = labels_term >= 0.5
    eps = 1e-7
    members = []
    for i in range(k):
        p = np.clip(p_term[i], eps, 1 - eps)
        bce = float(-np.mean(term * np.log(p) + (~term) * np.log(1 - p))) if len(p) else None
        m = _action_stats(action[i], labels_action, moving, term)
        m.update(binary_scores(p_term[i] >= omega, term))
        m["bce"] = bce
        members.append(m)
    ens_action = action.mean(axis=0)
    ens_term = ensemble_terminate(p_term, omega, kappa)
    ens = _action_stats(ens_action, labels_action, moving, term)
    ens.update(binary_scores(ens_term, term))
    per_subtask = {}
    for s, name in enumerate(subtask_names):
        sel = subtask == s
        if not sel.any():
            continue
        d = _action_stats(ens_action[sel], labels_action[sel], moving[sel], term[sel])
        d.update(binary_scores(ens_term[sel], term[sel]))
        d["frames"] = int(sel.sum())
        per_subtask[name] = d
    return {
        "frames": int(len(labels_term)),
        "positive_fraction": float(term.mean()) if len(term) else None,
        "omega": float(omega),
        "kappa": int(min(kappa, k)),
        "members": members,
        "ensemble": ens,
        "ensemble_by_subtask": per_subtask,
    }


def fit_uncertainty(
    action: np.ndarray,
    p_term: np.ndarray,
    labels_term: np.ndarray,
    subtask: np.ndarray,
    val_features: np.ndarray,
    train_features: np.ndarray,
    train_subtask: np.ndarray,
    lambda_mm: float,
    quantile: float = 0.99,
    p_term_gate: float = 0.5,
    subtask_names: tuple[str, ...] = ("pick", "place"),
) -> dict[str, Any]:
    """The thresholds of the safety signal (``deploy.policy.uncertainty``), per subtask.

    Disagreement: the ``quantile`` of the score over the held-out frames whose label is not
    terminal. OOD: crop-feature mean and covariance of the training frames, threshold the
    ``quantile`` of the Mahalanobis distance over all held-out frames (numpy's "higher" method:
    a score of the sample, so at most ``1 - quantile`` of them exceed it). Also reports the
    fraction of held-out frames each threshold flags (about ``1 - quantile`` by construction).

    Args:
        action, p_term: (K, N, 2), (K, N) member outputs on the N held-out frames.
        labels_term, subtask, val_features: (N,), (N,), (N, 7) of the held-out frames.
        train_features, train_subtask: (M, 7), (M,) of the training frames.
    """
    from deploy.policy.uncertainty import disagreement_batch, fit_feature_stats, ood

    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {quantile}")
    term = np.asarray(labels_term) >= 0.5
    dis = disagreement_batch(action, lambda_mm)
    out: dict[str, Any] = {}
    for s, name in enumerate(subtask_names):
        val = subtask == s
        fit = (
            (train_subtask == s)
            if (train_subtask == s).sum() > 1
            else np.ones(len(train_subtask), bool)
        )
        if not val.any():
            raise ValueError(f"no held-out {name} frames to fit the uncertainty thresholds on")
        mean, cov = fit_feature_stats(train_features[fit])
        inv = np.linalg.inv(cov)
        o = np.array([ood(f, mean, inv) for f in val_features[val]])
        nonterm = dis[val & ~term]
        d_thr = (
            float(np.quantile(nonterm, quantile, method="higher"))
            if nonterm.size
            else float(dis[val].max())
        )
        o_thr = float(np.quantile(o, quantile, method="higher"))
        gated = val & (p_term.mean(axis=0) < p_term_gate)
        out[name] = {
            "disagreement_threshold": d_thr,
            "ood_threshold": o_thr,
            "feature_mean": mean.tolist(),
            "feature_cov": cov.tolist(),
            "fit": {
                # the frames the disagreement threshold is the quantile of; with no non-terminal
                # held-out frame it is the largest score on all of them
                "disagreement_basis": "non-terminal" if nonterm.size else "all (max)",
                "val_frames": int(val.sum()),
                "val_nonterminal_frames": int(nonterm.size),
                "train_frames": int(fit.sum()),
                "disagreement_flagged_fraction": float(np.mean(nonterm > d_thr))
                if nonterm.size
                else 0.0,
                "disagreement_flagged_fraction_gated": float(np.mean(dis[gated] > d_thr))
                if gated.any()
                else 0.0,
                "ood_flagged_fraction": float(np.mean(o > o_thr)),
            },
        }
    return out
