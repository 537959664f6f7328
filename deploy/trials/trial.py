"""The paper's trial: 6 transfers left -> right, then the transferred blocks back right -> left.

A transfer is a successful pick followed by a successful place. A failed pick or place ends that
transfer and takes its block out of play, so a trial with failures has fewer than 12 transfers.
Success is decided by a ``Referee``: the simulator's judge, or on the robot the camera and the
jaw (``deploy.trials.vision_trial.VisionReferee``).

A block the perception does not report when its pick starts fails that pick before anything
moves (``status: "not_seen"``). A frame the perception refuses (``PerceptionError``) stops the
whole trial where it is: the robot holds and ``TrialResult.stopped`` says why.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Protocol

import numpy as np

from deploy.core.interfaces import Clock
from deploy.policy.coarse import CoarsePolicy, PickPlan, plan_pick
from deploy.vision.perception import PerceptionError

log = logging.getLogger(__name__)

LEFT_PEGS = (0, 1, 2, 3, 4, 5)
RIGHT_PEGS = (6, 7, 8, 9, 10, 11)


class Referee(Protocol):
    def pick_succeeded(self, block_id: int) -> bool: ...

    def place_succeeded(self, block_id: int, peg_id: int) -> bool: ...


class Observation(Protocol):
    """What the coarse planner perceives (``sim2d.Perception`` has this shape)."""

    pegs: np.ndarray
    blocks: list


@dataclass
class SubtaskRecord:
    """One pick or place: outcome and, if a correction ran, its numbers."""

    kind: str  # "pick" | "place"
    block_id: int
    peg_id: int
    success: bool
    correction: dict | None = None


@dataclass
class TransferRecord:
    block_id: int
    src_peg: int
    dst_peg: int
    pick_ok: bool
    place_ok: bool | None  # None: not attempted (pick failed)
    time_s: float
    subtasks: list[SubtaskRecord] = field(default_factory=list)

    @property
    def success(self) -> bool:
        return bool(self.pick_ok and self.place_ok)


Corrector = Callable[[str, int, np.ndarray], dict | None]
"""corrector(subtask, target_peg_id, target_peg_xy) -> correction summary, or None to skip.
It runs between approach and completion."""


@dataclass
class TrialResult:
    seed: int
    transfers: list[TransferRecord]
    sim_time_s: float
    stopped: str | None = None  # why the trial stopped early (a refused frame), or None

    def to_dict(self) -> dict:
        return {
            "seed": self.seed,
            "sim_time_s": self.sim_time_s,
            "stopped": self.stopped,
            "transfers": [asdict(t) | {"success": t.success} for t in self.transfers],
        }

    @classmethod
    def from_dict(cls, d: dict) -> TrialResult:
        """The inverse of :meth:`to_dict` (``success`` is derived, so it is dropped)."""
        transfers = []
        for t in d["transfers"]:
            fields = {k: v for k, v in t.items() if k not in ("success", "subtasks")}
            subs = [SubtaskRecord(**s) for s in t.get("subtasks", [])]
            transfers.append(TransferRecord(**fields, subtasks=subs))
        return cls(int(d["seed"]), transfers, float(d["sim_time_s"]))


#: Correction outcomes after which the completion runs; after any other ("fault", "aborted",
#: "uncertain", or one this runner does not know) the robot holds (fail safe).
COMPLETES_AFTER = ("terminated", "timeout", "settled")


def _unsafe(corr: dict | None) -> bool:
    """A correction that faulted (NaN outputs, no frames), was aborted, or held on the model's
    safety signal (``uncertain``): no completion. Any status this runner does not know is unsafe
    too. A ``timeout`` or ``settled`` still completes from where the tool is, as the coarse policy
    would."""
    if corr is None:
        return False
    return corr.get("status") not in COMPLETES_AFTER


def pick(
    coarse: CoarsePolicy,
    perceive: Callable[[], Observation],
    referee: Referee,
    block_id: int,
    peg_id: int,
    corrector: Corrector | None = None,
) -> tuple[SubtaskRecord, PickPlan | None]:
    """Approach, correct and grasp ``block_id`` on ``peg_id``; the plan is what the place needs
    (None when the block was not seen: the pick fails before anything moves)."""
    obs = perceive()
    b = next((b for b in obs.blocks if b.block_id == block_id), None)
    if b is None:
        log.warning("pick: block %d is not seen; not attempted", block_id)
        why = {"status": "not_seen", "reason": f"block {block_id} is not seen by the perception"}
        return SubtaskRecord("pick", block_id, peg_id, False, why), None
    plan = plan_pick(block_id, b.x, b.y, b.yaw, coarse.cfg.preferred_roll)
    coarse.approach_pick(plan)
    corr = corrector("pick", peg_id, obs.pegs[peg_id]) if corrector else None
    if _unsafe(corr):  # the visual servo faulted or was unsure: hold, do not grasp blind
        coarse.robot.hold()
        return SubtaskRecord("pick", block_id, peg_id, False, corr), plan
    coarse.complete_pick()
    ok = referee.pick_succeeded(block_id)
    if not ok:
        coarse.abandon_pick()
    return SubtaskRecord("pick", block_id, peg_id, ok, corr), plan


def place(
    coarse: CoarsePolicy,
    perceive: Callable[[], Observation],
    referee: Referee,
    plan: PickPlan,
    peg_id: int,
    corrector: Corrector | None = None,
) -> SubtaskRecord:
    """Carry the block picked by ``plan`` above ``peg_id``, correct, and drop it."""
    obs = perceive()
    coarse.approach_place(plan, obs.pegs[peg_id])
    corr = corrector("place", peg_id, obs.pegs[peg_id]) if corrector else None
    if _unsafe(corr):  # keep the block in the jaws rather than drop it blind
        coarse.robot.hold()
        return SubtaskRecord("place", plan.block_id, peg_id, False, corr)
    coarse.complete_place()
    ok = referee.place_succeeded(plan.block_id, peg_id)
    return SubtaskRecord("place", plan.block_id, peg_id, ok, corr)


def run_transfer(
    coarse: CoarsePolicy,
    clock: Clock,
    perceive: Callable[[], Observation],
    referee: Referee,
    block_id: int,
    src_peg: int,
    dst_peg: int,
    corrector: Corrector | None = None,
) -> TransferRecord:
    """Pick ``block_id`` from ``src_peg`` and place it on ``dst_peg``."""
    t0 = clock.now()
    rec = TransferRecord(block_id, src_peg, dst_peg, False, None, 0.0)
    sub, plan = pick(coarse, perceive, referee, block_id, src_peg, corrector)
    rec.subtasks.append(sub)
    rec.pick_ok = sub.success
    if rec.pick_ok and plan is not None:
        sub = place(coarse, perceive, referee, plan, dst_peg, corrector)
        rec.subtasks.append(sub)
        rec.place_ok = sub.success
    rec.time_s = clock.now() - t0
    return rec


def run_trial(
    coarse: CoarsePolicy,
    clock: Clock,
    perceive: Callable[[], Observation],
    referee: Referee,
    seed: int,
    corrector: Corrector | None = None,
    on_transfer: Callable[[TransferRecord], None] | None = None,
) -> TrialResult:
    """One full trial on a scene whose blocks start on the left pegs (block i on left peg i).

    Raises ``ValueError`` before anything moves if a block is not on a left peg or a right peg
    is taken; a frame the perception refuses later stops the trial (``stopped``)."""
    t_start = clock.now()
    transfers: list[TransferRecord] = []
    try:
        obs = perceive()
    except PerceptionError as e:
        coarse.robot.hold()
        return TrialResult(seed, transfers, 0.0, f"perception refused the first frame: {e}")
    start = {b.block_id: b.peg_id for b in obs.blocks}
    off = sorted(p for p in start.values() if p not in LEFT_PEGS)
    if off:
        raise ValueError(f"a trial starts with the blocks on the left pegs; pegs {off} hold one")
    moved: list[tuple[int, int, int]] = []
    plan = [(b, start[b], RIGHT_PEGS[LEFT_PEGS.index(start[b])]) for b in sorted(start)]
    try:
        for back in (False, True):
            for block_id, src, dst in moved if back else plan:
                rec = run_transfer(coarse, clock, perceive, referee, block_id, src, dst, corrector)
                transfers.append(rec)
                if on_transfer:
                    on_transfer(rec)
                if rec.success and not back:
                    moved.append((block_id, dst, src))
    except PerceptionError as e:
        coarse.robot.hold()
        log.error("trial %d stopped: perception refused a frame: %s", seed, e)
        return TrialResult(
            seed, transfers, clock.now() - t_start, f"perception refused a frame: {e}"
        )
    return TrialResult(seed, transfers, clock.now() - t_start)


def summarize(
    policy: str, instrument: str, seed: int, trials: list[TrialResult], wall_time_s: float
) -> dict:
    """The JSON fields of ``ivs-deploy eval`` (rates as fractions, times in seconds)."""
    picks = [s for t in trials for tr in t.transfers for s in tr.subtasks if s.kind == "pick"]
    places = [s for t in trials for tr in t.transfers for s in tr.subtasks if s.kind == "place"]
    transfers = [tr for t in trials for tr in t.transfers]
    ok = [tr for tr in transfers if tr.success]

    def rate(n: int, d: int) -> float:
        return n / d if d else 0.0

    out = {
        "policy": policy,
        "instrument": instrument,
        "trials": len(trials),
        "seed": seed,
        "picks_attempted": len(picks),
        "picks_succeeded": sum(s.success for s in picks),
        "places_attempted": len(places),
        "places_succeeded": sum(s.success for s in places),
        "transfers_attempted": len(transfers),
        "transfers_succeeded": len(ok),
        "pick_success_rate": rate(sum(s.success for s in picks), len(picks)),
        "place_success_rate": rate(sum(s.success for s in places), len(places)),
        "transfer_success_rate": rate(len(ok), len(transfers)),
        "mean_transfer_time_s": float(np.mean([tr.time_s for tr in ok])) if ok else 0.0,
        "sim_time_s": float(sum(t.sim_time_s for t in trials)),
        "wall_time_s": float(wall_time_s),
        "stopped": [{"seed": t.seed, "reason": t.stopped} for t in trials if t.stopped],
    }
    return out
