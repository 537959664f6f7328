"""The paper's demonstration protocol, driven by the tool (docs/CONTRACTS.md).

For each of the 12 target pegs x {pick, place} x ``reps`` repetitions the backend sets the scene
(neighbouring pegs carry randomly placed blocks; for place the block is in the jaws) and puts the
tool at a random start within 5 mm of the goal; the operator corrects towards the goal while the
tool records at 5 Hz, ends the demonstration, and accepts it or discards and redoes it. Pause
and quit work at any time. Progress (done / total, per peg) is always visible, and a session
resumes from what the store already holds: the trial list is recomputed from the store's counts,
and each trial's seed depends only on (seed, subtask, peg, repetition, attempt), so a resumed
session re-records exactly what an uninterrupted one would have.

The protocol is independent of where frames come from (``Backend``) and who decides (``Operator``).
"""

from __future__ import annotations

import enum
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from collect.schema import SUBTASKS
from collect.store import DemoWriter
from deploy.core.kit import N_PEGS

log = logging.getLogger(__name__)


def camera_attrs(
    width: int, height: int, world_to_pixel: Any, model: str, **extra: Any
) -> dict[str, Any]:
    """The store's ``camera`` root attr, as every backend writes it (``collect.schema``
    validates it; docs/FORMAT.md): image size, the 2x3 world(mm)->pixel affine, the camera
    model's name, no intrinsics (a top-down camera registered by its affine), and ``extra``."""
    return {
        "width": int(width),
        "height": int(height),
        "world_to_pixel": np.asarray(world_to_pixel, dtype=float).tolist(),
        "intrinsics": None,
        "model": model,
        **extra,
    }


def camera_affine(attrs: dict[str, Any]) -> np.ndarray | None:
    """The 2x3 world->pixel affine of a store's root attrs (None when absent or malformed)."""
    cam = attrs.get("camera") or {}
    a = np.asarray(cam.get("world_to_pixel", []), dtype=float)
    return a if a.shape == (2, 3) else None


@dataclass(frozen=True)
class ProtocolConfig:
    """What to record and how often."""

    reps: int = 15  # demonstrations per (peg, subtask)
    pegs: tuple[int, ...] = tuple(range(N_PEGS))  # target pegs
    subtasks: tuple[str, ...] = SUBTASKS
    seed: int = 0  # base seed of every trial's scene and start
    fps: float = 5.0  # recording rate (the paper's 5 Hz)
    control_hz: float = 20.0  # how often the operator is polled
    max_episode_s: float = 30.0  # a recording is stopped (and reviewed) after this long

    def __post_init__(self) -> None:
        if self.reps < 1:
            raise ValueError(f"reps must be >= 1, got {self.reps}")
        bad = [p for p in self.pegs if not 0 <= p < N_PEGS]
        if bad or not self.pegs:
            raise ValueError(f"pegs must be ids in 0..{N_PEGS - 1}, got {self.pegs}")
        if set(self.subtasks) - set(SUBTASKS) or not self.subtasks:
            raise ValueError(f"subtasks must be from {SUBTASKS}, got {self.subtasks}")
        if not (0 < self.fps <= self.control_hz):
            raise ValueError("need 0 < fps <= control_hz")

    @property
    def total(self) -> int:
        return self.reps * len(self.pegs) * len(self.subtasks)


@dataclass(frozen=True)
class Trial:
    """One demonstration to record."""

    subtask: str
    peg: int
    rep: int  # 0-based repetition index for (subtask, peg)
    attempt: int  # 0 for the first try, +1 for each redo
    seed: int  # scene / start / operator seed, a function of the fields above


def trial_seed(base: int, subtask: str, peg: int, rep: int, attempt: int) -> int:
    """A 31-bit seed that depends only on its arguments."""
    ss = np.random.SeedSequence([base & 0xFFFFFFFF, SUBTASKS.index(subtask), peg, rep, attempt])
    return int(ss.generate_state(1)[0] >> 1)


def pending(counts: dict[tuple[str, int], int], cfg: ProtocolConfig) -> list[tuple[str, int, int]]:
    """(subtask, peg, rep) still to record, repetition-major so a partial session stays balanced."""
    todo = []
    for rep in range(cfg.reps):
        for peg in cfg.pegs:
            for subtask in cfg.subtasks:
                if counts.get((subtask, peg), 0) <= rep:
                    todo.append((subtask, peg, rep))
    return todo


def progress_text(counts: dict[tuple[str, int], int], cfg: ProtocolConfig) -> str:
    """Done / total overall and per peg, e.g. ``pick 3/15`` per subtask."""
    done = sum(min(counts.get((s, p), 0), cfg.reps) for s in cfg.subtasks for p in cfg.pegs)
    lines = [f"progress {done}/{cfg.total}"]
    head = "  peg   " + "".join(f"{p:>6}" for p in cfg.pegs)
    lines.append(head)
    for s in cfg.subtasks:
        row = "".join(f"{min(counts.get((s, p), 0), cfg.reps):>3}/{cfg.reps:<2}" for p in cfg.pegs)
        lines.append(f"  {s:5} {row}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# What the loop talks to


class Event(enum.Enum):
    """What an operator can say while recording."""

    END = "end"  # the demonstration is done: review it
    PAUSE = "pause"  # stop the clock and the recording until RESUME
    RESUME = "resume"
    REDO = "redo"  # discard what was recorded and restart this trial
    QUIT = "quit"  # discard the episode in flight and stop the session


class Verdict(enum.Enum):
    """What an operator decides after a demonstration."""

    ACCEPT = "accept"
    REDO = "redo"  # discard it and record the trial again
    QUIT = "quit"  # discard it and stop


@dataclass
class Scene:
    """A staged trial: what the store needs to know, and what a supervisor may look at."""

    trial: Trial
    peg_px: tuple[float, float]  # target peg centre in the image (u, v)
    description: str  # one line for the operator ("pick the block on peg 3")
    truth: Any = None  # backend-specific ground truth (simulator only)


class Backend(Protocol):
    """Where frames come from: the simulator or the dVRK."""

    name: str
    instrument: str

    def store_attrs(self) -> dict[str, Any]:
        """Root attrs for a new store: fps, camera, producer."""
        ...

    def stage(self, trial: Trial) -> Scene:
        """Set the scene up for ``trial`` (or ask the operator to) and put the tool at its start."""
        ...

    def now(self) -> float: ...

    def advance(self, t: float) -> None:
        """Let time run until ``t`` (the simulator steps its physics; a robot waits)."""
        ...

    def frame(self) -> dict[str, Any]:
        """One recorded frame: rgb, encoder_xy, roll, jaw_open, t (+ backend extras)."""
        ...

    def pause(self, paused: bool) -> None:
        """Stop / restart the backend's clock while the session is paused (a robot ignores it)."""
        ...


class Operator(Protocol):
    """Who demonstrates: a scripted supervisor, a keyboard, a surgeon at the console."""

    name: str

    def start(self, scene: Scene, backend: Backend) -> Event | None:
        """A new demonstration begins (the tool is at its start); may block until the operator
        is ready, and may answer QUIT (or REDO) instead of starting."""
        ...

    def act(self, now: float) -> Event | None:
        """Called at ``control_hz`` while recording: move the tool, or say what happens next."""
        ...

    def review(self, scene: Scene, frames: int) -> Verdict:
        """The demonstration ended: accept it, or discard and redo it, or quit."""
        ...


# ----------------------------------------------------------------------------------------------
# The session loop


@dataclass
class SessionResult:
    """What a session did."""

    accepted: int = 0
    redone: int = 0
    quit: bool = False
    frames: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SUBTASKS, 0))
    episodes: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SUBTASKS, 0))
    wall_s: float = 0.0
    complete: bool = False  # every trial of the protocol is in the store

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def run_protocol(
    cfg: ProtocolConfig,
    backend: Backend,
    operator: Operator,
    writer: DemoWriter,
    *,
    on_start: Callable[[Trial, Scene], None] | None = None,
    on_done: Callable[[Trial, Verdict, int], None] | None = None,
) -> SessionResult:
    """Record every trial the store does not hold yet; returns what this session did.

    ``on_start(trial, scene)`` runs when a trial is staged (show progress and instructions);
    ``on_done(trial, verdict, frames)`` after the operator's verdict, before anything else moves.
    """
    result = SessionResult()
    t_wall = time.monotonic()
    for subtask, peg, rep in _trials(writer, cfg):
        attempt = 0
        while True:
            trial = Trial(
                subtask, peg, rep, attempt, trial_seed(cfg.seed, subtask, peg, rep, attempt)
            )
            verdict = _record_one(cfg, backend, operator, writer, trial, on_start)
            frames = writer.episode_frames
            if on_done is not None:
                on_done(trial, verdict, frames)
            if verdict == Verdict.ACCEPT:
                writer.commit_episode()
                result.accepted += 1
                result.frames[subtask] += frames
                result.episodes[subtask] += 1
                break
            writer.discard_episode()
            if verdict == Verdict.QUIT:
                result.quit = True
                result.wall_s = time.monotonic() - t_wall
                log.info("session quit by the operator")
                return result
            result.redone += 1
            attempt += 1
    result.wall_s = time.monotonic() - t_wall
    result.complete = not pending(writer.counts(), cfg)
    return result


def _trials(writer: DemoWriter, cfg: ProtocolConfig) -> Iterator[tuple[str, int, int]]:
    """The next trial, recomputed from the store after every commit."""
    while True:
        todo = pending(writer.counts(), cfg)
        if not todo:
            return
        yield todo[0]


def _record_one(
    cfg: ProtocolConfig,
    backend: Backend,
    operator: Operator,
    writer: DemoWriter,
    trial: Trial,
    on_start: Callable[[Trial, Scene], None] | None,
) -> Verdict:
    """Stage, record until the operator ends, and return the operator's verdict.

    Leaves the episode buffered in ``writer`` for the caller to commit or discard.
    """
    scene = backend.stage(trial)
    if on_start is not None:
        on_start(trial, scene)
    writer.begin_episode(
        {
            "subtask": trial.subtask,
            "peg": trial.peg,
            "peg_px": scene.peg_px,
            "instrument": backend.instrument,
            "operator": operator.name,
            "seed": trial.seed,
            "start_time": time.time(),
        }
    )
    event = operator.start(scene, backend)
    if event in (Event.QUIT, Event.REDO):
        return Verdict(event.value)
    period, tick = 1.0 / cfg.fps, 1.0 / cfg.control_hz
    t0 = backend.now()
    next_frame, last_frame, paused = t0, -np.inf, False
    while True:
        now = backend.now()
        if not paused and now >= next_frame - 1e-9:
            writer.add_frame(**backend.frame())
            last_frame, next_frame = now, next_frame + period
        event = operator.act(now)
        if event == Event.QUIT:
            return Verdict.QUIT
        if event == Event.REDO:
            return Verdict.REDO
        if event in (Event.PAUSE, Event.RESUME) and (event == Event.PAUSE) != paused:
            paused = event == Event.PAUSE
            backend.pause(paused)
            if not paused:
                next_frame = backend.now()
            log.info("recording %s", "paused" if paused else "resumed")
        if event == Event.END or (not paused and now - t0 > cfg.max_episode_s):
            if event != Event.END:
                log.warning("episode reached max_episode_s=%.0f s: stopped", cfg.max_episode_s)
            if now - last_frame >= 0.5 * period:  # the pose at the end is the goal: keep it
                writer.add_frame(**backend.frame())
            break
        backend.advance(min(next_frame, now + tick) if not paused else now + tick)
    return operator.review(scene, writer.episode_frames)
