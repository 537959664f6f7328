"""The paper's trial: 6 transfers left -> right, then the transferred blocks back right -> left.

A transfer is a successful pick followed by a successful place. A failed pick or place ends that
transfer and takes its block out of play, so a trial with failures has fewer than 12 transfers.
Success is decided by a ``Referee``: the simulator's judge, or on the robot the camera and the
jaw (``deploy.trials.vision_trial.VisionReferee``).

A block the perception does not report when its pick starts fails that pick before anything
moves (``status: "not_seen"``). A frame the perception refuses (``PerceptionError``) stops the
whole trial where it is: the robot holds and ``TrialResult.stopped`` says why.

What a correction's outcome permits next is this one table (``NEXT_AFTER``, ``next_step``;
docs/DEPLOY.md, "What a correction permits next"). "Flagged" counts the queries the model's
safety signal flagged uncertain (``uncertain_count`` of the correction's ``queries``):

    outcome                      flagged          next
    terminated, settled          any              complete: grasp / drop; the trial goes on
    timeout                      at most half     complete: grasp / drop; the trial goes on
    timeout                      more than half   stop: hold, no grasp, no drop; the trial stops
                                                  (the model did not recognise most of what it
                                                  saw and steered blind: a swapped-channel
                                                  camera, a scene unlike its training)
    uncertain                    (n in a row)     hold: no grasp, no drop; after a pick the
                                                  trial goes on (jaws open, nothing held); after
                                                  a place it stops (the block is still in the
                                                  jaws: the next approach would open them
                                                  elsewhere)
    fault, aborted, any other    -                stop: hold, no grasp, no drop; the trial
                                                  stops (``TrialResult.stopped`` says why)
    no correction (UNCAL, CAL)   -                complete

Flagged queries without a query count to weigh them against stop too (fail safe). Half, not
"all": one unflagged tick among a hundred must not let a blind correction grasp. A correction
that converged by itself (a termination vote, or a place that settled) completes however many
of its queries were flagged, as the paper's loop would: the signal alone is no gate (README),
and with the CI regression model on seeds 60000-60019 of A, B and C settled places with up to
37 of their 37 queries flagged seated their block.
"""

from __future__ import annotations

import logging
import math
import numbers
from collections.abc import Callable, Mapping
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
    # What the correction's outcome permitted (NEXT_AFTER): "complete", "hold" or "stop"; None
    # when no correction ran.
    verdict: str | None = None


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
        return cls(int(d["seed"]), transfers, float(d["sim_time_s"]), d.get("stopped"))


COMPLETE, HOLD, STOP = "complete", "hold", "stop"
#: What a correction's outcome permits next (the module docstring's table); an outcome not here
#: stops (fail safe).
NEXT_AFTER = {
    "terminated": COMPLETE,
    "timeout": COMPLETE,
    "settled": COMPLETE,
    "uncertain": HOLD,
    "fault": STOP,
    "aborted": STOP,
}
#: Outcomes after which the completion may run (a timeout: unless dominated by flagged queries).
COMPLETES_AFTER = tuple(k for k, v in NEXT_AFTER.items() if v == COMPLETE)
#: A timeout with more than this fraction of its queries flagged uncertain stops.
UNCERTAIN_DOMINATED = 0.5


def _count(v: object) -> int | None:
    """A non-negative integer count, or None."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return None
    if isinstance(v, numbers.Integral):
        return int(v) if v >= 0 else None
    f = float(v)
    return int(f) if math.isfinite(f) and f >= 0 and f.is_integer() else None


def next_step(corr: Mapping | None) -> tuple[str, str | None]:
    """What a correction summary permits next: ``(COMPLETE | HOLD | STOP, why)`` (``why`` is
    None for a completion). ``corr`` None: no correction ran (UNCAL, CAL), complete."""
    if corr is None:
        return COMPLETE, None
    if not isinstance(corr, Mapping):
        return STOP, f"the corrector returned {type(corr).__name__}, not a correction summary"
    status = corr.get("status")
    verdict = NEXT_AFTER.get(status, STOP) if isinstance(status, str) else STOP
    if verdict != COMPLETE:
        error = corr.get("error")
        return verdict, f"the correction ended {status!r}" + (f": {error}" if error else "")
    flagged = _count(corr.get("uncertain_count", 0) or 0)
    queries = _count(corr.get("queries"))
    if flagged is None:
        return STOP, f"the correction's uncertain_count {corr.get('uncertain_count')!r} is no count"
    if flagged and (queries is None or queries < flagged):
        return STOP, (
            f"the correction ended {status!r} with {flagged} flagged queries but no query count "
            f"({corr.get('queries')!r}) to weigh them against"
        )
    if status == "timeout" and flagged and flagged / queries > UNCERTAIN_DOMINATED:
        return STOP, (
            f"the correction ended {status!r} with {flagged} of its {queries} queries flagged "
            "uncertain: the model did not recognise most of what it saw and steered blind"
        )
    return COMPLETE, None


def _stops_trial(sub: SubtaskRecord) -> str | None:
    """Why the trial stops after ``sub`` (the table), or None."""
    if sub.verdict == STOP or (sub.verdict == HOLD and sub.kind == "place"):
        why = next_step(sub.correction)[1]
        held = "; the block is still in the jaws" if sub.kind == "place" else ""
        return f"{sub.kind} of block {sub.block_id} on peg {sub.peg_id}: {why}{held}"
    return None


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
    verdict, why = next_step(corr)
    ran = None if corr is None else verdict
    if verdict != COMPLETE:  # the visual servo faulted or was unsure: hold, do not grasp blind
        coarse.robot.hold()
        log.warning("pick of block %d: %s; holding, no grasp", block_id, why)
        return SubtaskRecord("pick", block_id, peg_id, False, corr, ran), plan
    coarse.complete_pick()
    ok = referee.pick_succeeded(block_id)
    if not ok:
        coarse.abandon_pick()
    return SubtaskRecord("pick", block_id, peg_id, ok, corr, ran), plan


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
    verdict, why = next_step(corr)
    ran = None if corr is None else verdict
    if verdict != COMPLETE:  # keep the block in the jaws rather than drop it blind
        coarse.robot.hold()
        log.warning("place of block %d: %s; holding, no drop", plan.block_id, why)
        return SubtaskRecord("place", plan.block_id, peg_id, False, corr, ran)
    coarse.complete_place()
    ok = referee.place_succeeded(plan.block_id, peg_id)
    return SubtaskRecord("place", plan.block_id, peg_id, ok, corr, ran)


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
    """Pick ``block_id`` from ``src_peg`` and place it on ``dst_peg`` (no place after a pick
    that did not complete)."""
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
    is taken; a frame the perception refuses later, or a correction whose outcome stops (the
    module docstring's table), stops the trial (``stopped``) with the robot holding."""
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
                why = next((w for w in map(_stops_trial, rec.subtasks) if w), None)
                if why is not None:
                    coarse.robot.hold()
                    log.error("trial %d stopped: %s", seed, why)
                    return TrialResult(seed, transfers, clock.now() - t_start, why)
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
