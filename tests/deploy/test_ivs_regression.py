"""CI regression: IVS with the committed small ensemble must keep beating UNCAL in the simulator.

The model (tests/assets/regress_A_k4.onnx, ~1 MB) was trained on instrument A's 360 scripted
demonstrations by ``just regress-model``. The test first proves the model still matches the
simulator and code: the sidecar records a digest of preprocessed crops rendered by the current
simulator at fixed seeds, and the shipped model's outputs on them. If the renderer, the
preprocessing or the model contract changes, the digest check fails and says to regenerate.
Then it runs IVS and UNCAL on instrument B (backlash: UNCAL's worst case) on seeds kept for this
test and fails if IVS's transfer success drops.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from deploy.trials.eval import EvalConfig, evaluate

ASSETS = Path(__file__).resolve().parents[1] / "assets"
MODEL = ASSETS / "regress_A_k4.onnx"
SIDECAR = ASSETS / "regress_A_k4.json"
SEED = 90000  # regression seeds: never used for tuning


def reference_crops() -> np.ndarray:
    """Crops of scenes the current simulator renders at fixed seeds (pick and place views)."""
    from deploy.policy.preprocess import PreprocessConfig, preprocess
    from sim2d import PegWorld, Pose

    crops = []
    for seed in range(3):
        w = PegWorld("A", seed=seed)
        b = w.perceive().blocks[seed]
        w.robot.move_to(Pose(b.x + 4.0, b.y + 1.0, 0.0))
        w.clock.sleep(6.0)
        centre = w.camera.world_to_pixel(np.array([b.x, b.y]))
        crops.append(preprocess(w.camera.read().rgb, centre, PreprocessConfig()))
    return np.stack(crops)


def crops_digest(crops: np.ndarray) -> str:
    import hashlib

    return hashlib.blake2b(crops.tobytes(), digest_size=16).hexdigest()


def test_committed_model_matches_current_simulator_and_code():
    from deploy.policy.onnx_policy import OnnxEnsemble

    side = json.loads(SIDECAR.read_text())
    crops = reference_crops()
    assert crops_digest(crops) == side["crops_digest"], (
        "the simulator's frames or the preprocessing changed since the regression model was "
        "trained: regenerate it with `just regress-model` (and check IVS still works)"
    )
    pol = OnnxEnsemble(MODEL)
    acts = np.stack([pol.query(c, "pick").actions for c in crops])
    assert np.allclose(acts, np.array(side["pick_actions"]), atol=1e-4)


@pytest.mark.slow
def test_ivs_beats_uncal_on_instrument_b():
    side = json.loads(SIDECAR.read_text())
    extra = {"omega": side["omega"], "kappa": side["kappa"]}
    ivs, _ = evaluate(
        EvalConfig(
            policy="ivs", model=str(MODEL), instrument="B", trials=3, seed=SEED, extra=extra
        ),
        progress=False,
    )
    uncal, _ = evaluate(
        EvalConfig(policy="uncal", instrument="B", trials=3, seed=SEED), progress=False
    )
    assert uncal["transfer_success_rate"] < 0.6  # the test can fail: B is hard without vision
    assert ivs["transfer_success_rate"] >= 0.9, ivs
    assert ivs["transfer_success_rate"] >= uncal["transfer_success_rate"] + 0.3
    n = ivs["pick"]["corrections"] + ivs["place"]["corrections"]
    unvoted = sum(
        ivs[k]["correction_timeouts"] + ivs[k]["correction_settled"] for k in ("pick", "place")
    )
    assert unvoted <= 0.15 * n, f"{unvoted} of {n} corrections ended without a termination vote"
