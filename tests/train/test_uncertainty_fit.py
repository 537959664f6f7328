"""The safety signal's thresholds: the quantile is what it says on held-out frames."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.policy.uncertainty import N_FEATURES, disagreement_batch
from train.metrics import fit_uncertainty


def _frames(rng: np.random.Generator, n: int, k: int = 4):
    base = rng.normal(size=(n, 2))
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    action = base[None] + rng.normal(scale=rng.uniform(0.05, 0.6, size=(1, n, 1)), size=(k, n, 2))
    p_term = rng.uniform(0, 1, size=(k, n))
    term = rng.uniform(size=n) < 0.3
    subtask = rng.integers(0, 2, size=n)
    feats = rng.normal(loc=0.5, scale=0.05, size=(n, N_FEATURES))
    return action, p_term, term.astype(np.float32), subtask, feats


@pytest.mark.parametrize("quantile", [0.9, 0.99])
def test_thresholds_flag_one_minus_quantile_of_held_out_frames(quantile: float) -> None:
    rng = np.random.default_rng(3)
    action, p_term, term, subtask, feats = _frames(rng, 6000)
    train_feats = rng.normal(loc=0.5, scale=0.05, size=(4000, N_FEATURES))
    train_sub = rng.integers(0, 2, size=4000)
    out = fit_uncertainty(
        action, p_term, term, subtask, feats, train_feats, train_sub, 1.0, quantile
    )
    dis = disagreement_batch(action, 1.0)
    for s, name in enumerate(("pick", "place")):
        d = out[name]
        sel = (subtask == s) & (term < 0.5)
        frac = float(np.mean(dis[sel] > d["disagreement_threshold"]))
        assert frac == pytest.approx(1 - quantile, abs=0.01)
        assert d["fit"]["disagreement_flagged_fraction"] == pytest.approx(frac)
        assert d["fit"]["ood_flagged_fraction"] == pytest.approx(1 - quantile, abs=0.01)
        assert d["fit"]["val_nonterminal_frames"] == int(sel.sum())
        assert len(d["feature_mean"]) == N_FEATURES
        assert np.allclose(d["feature_cov"], np.transpose(d["feature_cov"]))
    # terminal frames do not count: making them wildly disagreeing leaves the threshold alone
    wild = action.copy()
    wild[:, term >= 0.5] *= -rng.uniform(1, 5, size=(4, int((term >= 0.5).sum()), 1))
    again = fit_uncertainty(
        wild, p_term, term, subtask, feats, train_feats, train_sub, 1.0, quantile
    )
    assert again["pick"]["disagreement_threshold"] == out["pick"]["disagreement_threshold"]


def test_bad_quantile_and_missing_subtask() -> None:
    rng = np.random.default_rng(0)
    action, p_term, term, subtask, feats = _frames(rng, 50)
    with pytest.raises(ValueError, match="quantile"):
        fit_uncertainty(action, p_term, term, subtask, feats, feats, subtask, 1.0, 1.0)
    with pytest.raises(ValueError, match="place"):
        zeros = np.zeros_like(subtask)
        fit_uncertainty(action, p_term, term, zeros, feats, feats, zeros, 1.0, 0.99)
