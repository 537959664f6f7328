"""``EvalConfig``: what one evaluation run is (policy, instrument, trials, seeds, perception).

Its own module so that the pieces ``deploy.trials.eval`` assembles (the correctors) can name it
without importing the evaluator; ``deploy.trials.eval`` re-exports it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from deploy.policy.coarse import CoarseConfig
from deploy.policy.servo import ON_UNCERTAIN


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run: ``trials`` trials, trial i on seed ``seed + i``."""

    policy: str = "uncal"  # "uncal" | "ivs" | "cal"
    instrument: str = "A"  # shipped profile name or TOML path
    trials: int = 10
    seed: int = 0
    workers: int = 0  # 0 = all cores
    model: str | None = None  # ONNX ensemble (ivs)
    ensemble_size: int | None = None  # use the first K members (ivs)
    calibration: str | None = None  # ONNX calibration model (cal)
    # "truth" (judge + noise; the scripts' tables) | "vision" (deploy.vision.perception, RGB-D; the
    # default of `ivs-deploy eval`, validated against truth in docs/PERCEPTION.md)
    perception: str = "truth"
    camera: str | None = None  # camera profile name or TOML path (None = the nominal mount)
    registration: str | None = None  # vision: registration TOML whose board_to_px is the prior
    probe_tip_error: bool = True  # record true tip error at the end of each approach (sim only)
    # The model's safety signal (ivs; deploy/policy/servo.py): "hold" holds and ends the correction
    # as "uncertain", "report" only records it, "ignore" neither.
    on_uncertain: str = "report"
    uncertain_ticks: int = 3  # consecutive uncertain ticks before "hold" acts
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    extra: dict = field(default_factory=dict)  # policy-specific overrides

    def __post_init__(self) -> None:
        if self.on_uncertain not in ON_UNCERTAIN:
            raise ValueError(
                f"EvalConfig.on_uncertain must be one of {ON_UNCERTAIN}, got {self.on_uncertain!r}"
            )
        t = self.uncertain_ticks
        if isinstance(t, bool) or not isinstance(t, int) or t < 1:
            raise ValueError(f"EvalConfig.uncertain_ticks must be an integer >= 1, got {t!r}")
