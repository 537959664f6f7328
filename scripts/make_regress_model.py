"""Regenerate the CI regression model (tests/assets/regress_A_k4.onnx + its sidecar JSON).

    python scripts/make_regress_model.py --data data/demos_A

Trains a small 4-member ensemble (8/16/32/32 channels, 64-wide heads) on an instrument-A demo
store, exports it, and writes the sidecar: the digest of the reference crops the current
simulator renders, the model's outputs on them, and the deploy thresholds.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "deploy"))  # the regression test owns the crops

from test_ivs_regression import MODEL, SIDECAR, crops_digest, reference_crops  # noqa: E402

from train.fit import FitConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--data", default="data/demos_A", help="demo store")
    ap.add_argument("--run", default="runs/regress_A_k4", help="run directory")
    ap.add_argument("--epochs", type=int, default=FitConfig.epochs, help="training epochs")
    ap.add_argument("--omega", type=float, default=FitConfig.omega, help="termination threshold")
    ap.add_argument("--kappa", type=int, default=FitConfig.kappa, help="members that must agree")
    args = ap.parse_args()
    bin_ = Path(sys.executable).parent
    subprocess.run(
        [
            str(bin_ / "ivs-train"),
            "fit",
            "--data",
            args.data,
            "--out",
            args.run,
            "--ensemble",
            "4",
            "--epochs",
            str(args.epochs),
            "--channels",
            "8,16,32,32",
            "--hidden",
            "64",
        ],
        check=True,
    )
    MODEL.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [
            str(bin_ / "ivs-train"),
            "export",
            "--run",
            args.run,
            "--out",
            str(MODEL),
            "--omega",
            str(args.omega),
            "--kappa",
            str(args.kappa),
        ],
        check=True,
    )
    from deploy.policy.onnx_policy import OnnxEnsemble

    crops = reference_crops()
    pol = OnnxEnsemble(MODEL)
    acts = np.stack([pol.query(c, "pick").actions for c in crops])
    SIDECAR.write_text(
        json.dumps(
            {
                "crops_digest": crops_digest(crops),
                "pick_actions": acts.tolist(),
                "omega": args.omega,
                "kappa": args.kappa,
                "data": args.data,
            },
            indent=2,
        )
    )
    print(f"wrote {MODEL} and {SIDECAR}")


if __name__ == "__main__":
    main()
