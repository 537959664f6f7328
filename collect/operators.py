"""Who demonstrates: a scripted supervisor, a keyboard in the terminal, a surgeon at the dVRK.

- `ScriptedSupervisor` stands in for a human on the simulator. It looks at what a human sees
  (the true tip, block and peg, through the simulator's judge), estimates the remaining error
  with some noise, and guides the tool towards it at a careful pace: a reaction time before it
  starts, the hand re-aimed every few tenths of a second with some over- or undershoot, the
  occasional hesitation. It stops and ends once the error looks small enough (a tolerance drawn
  per episode; now and then an impatient one), or gives up after a few seconds: not perfect.
- `KeyboardTeleop` drives the simulated tool from the terminal (raw keys, works over SSH, no
  window) and writes the newest frame to a PNG the operator keeps open in any image viewer.
- `ConsoleRecorder` is for the dVRK: the surgeon console's own teleoperation moves the arm; this
  operator only segments demonstrations (start / end / accept / redo / pause / quit) with keys.

Keys come from a `KeySource`: `TerminalKeys` (raw mode on a tty) or `ScriptedKeys` (tests).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import sys
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO

import numpy as np

from collect.protocol import Event, Scene, Verdict
from deploy.core.files import replace_into

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# Scripted supervisor


@dataclass(frozen=True)
class SupervisorConfig:
    """Pace and imperfection of the scripted supervisor.

    Defaults give about 13 frames per pick and 11 per place at 5 Hz (the paper: 2400 and 1804
    frames for 180 each), a smooth approach (about half the frames within 2 mm of the end pose),
    and final errors of a few tenths of a mm with a tail towards 1 mm.
    """

    first_reaction_s: tuple[float, float] = (0.4, 0.7)  # before the first move (uniform)
    reaction_s: tuple[float, float] = (0.2, 0.35)  # between re-aims of the hand
    hesitate_p: float = 0.12  # chance of an extra pause before a move
    hesitate_s: tuple[float, float] = (0.25, 0.7)
    eye_sigma_mm: float = 0.3  # noise of the human's estimate of the remaining error
    gain: tuple[float, float] = (0.8, 1.0)  # fraction of the seen error each move covers
    max_step_mm: float = 1.5  # farthest the hand aims at once
    hand_sigma: float = 0.12  # relative noise of each move (direction and length)
    speed_mm_s: float = 3.0  # a careful hand
    end_tol_mm: tuple[float, float] = (0.5, 1.0)  # pick: "looks right" below this (per episode)
    place_end_tol_mm: tuple[float, float] = (0.8, 1.6)  # place: the hole is forgiving
    dwell_s: tuple[float, float] = (0.05, 0.2)  # how long it must look right before ending
    give_up_s: float = 4.5  # ends anyway after this long
    impatient_p: float = 0.06  # chance of ending as soon as the error looks below impatient_mm
    impatient_mm: float = 1.8
    redo_above_mm: float = 2.0  # review: redo when the final error looks larger than this


class ScriptedSupervisor:
    """An imperfect, human-paced corrector for the simulator (`collect.protocol.Operator`)."""

    name = "scripted-supervisor"

    def __init__(self, cfg: SupervisorConfig | None = None) -> None:
        self.cfg = cfg or SupervisorConfig()
        self.backend: Any = None
        self.rng = np.random.default_rng(0)

    def start(self, scene: Scene, backend: Any) -> Event | None:
        c = self.cfg
        self.backend = backend
        self.rng = np.random.default_rng([scene.trial.seed, 11])
        self.t0 = backend.now()
        self.next_move = self.t0 + self._u(c.first_reaction_s)
        self.tol = self._u(c.end_tol_mm if scene.trial.subtask == "pick" else c.place_end_tol_mm)
        self.impatient = bool(self.rng.uniform() < c.impatient_p)
        self.looks_right_since: float | None = None
        self.dwell = self._u(c.dwell_s)
        return None

    def _u(self, lo_hi: tuple[float, float]) -> float:
        return float(self.rng.uniform(*lo_hi))

    def _seen_error(self) -> np.ndarray:
        return self.backend.truth_error() + self.rng.normal(0.0, self.cfg.eye_sigma_mm, 2)

    def act(self, now: float) -> Event | None:
        c = self.cfg
        if now - self.t0 > c.give_up_s:
            return Event.END
        if now < self.next_move:
            return None
        err = self._seen_error()
        dist = float(np.linalg.norm(err))
        tol = c.impatient_mm if self.impatient else self.tol
        if dist <= tol:
            if self.looks_right_since is None:
                self.looks_right_since = now
                self.backend.world.robot.hold()  # looks right: the hand stops
            if now - self.looks_right_since >= self.dwell:
                return Event.END
            self.next_move = now + 0.1
            return None
        self.looks_right_since = None
        step = err * self._u(c.gain)
        n = float(np.linalg.norm(step))
        if n > c.max_step_mm:
            step *= c.max_step_mm / n
            n = c.max_step_mm
        step = step * (1 + self.rng.normal(0, c.hand_sigma)) + self.rng.normal(
            0, c.hand_sigma * n / math.sqrt(2), 2
        )
        # Re-aim the hand from where the tool is commanded now, at a careful speed.
        self.backend.move_from_setpoint(float(step[0]), float(step[1]), speed=c.speed_mm_s)
        wait = self._u(c.reaction_s)
        if self.rng.uniform() < c.hesitate_p:
            wait += self._u(c.hesitate_s)
        self.next_move = now + wait
        return None

    def review(self, scene: Scene, frames: int) -> Verdict:
        seen = float(np.linalg.norm(self._seen_error()))
        if seen > self.cfg.redo_above_mm:
            log.debug("supervisor redoes %s peg %d: ended %.1f mm off", scene.trial.subtask,
                     scene.trial.peg, seen)  # fmt: skip
            return Verdict.REDO
        return Verdict.ACCEPT


# ----------------------------------------------------------------------------------------------
# Keys


class KeySource(Protocol):
    """Where key presses come from."""

    def get(self, timeout: float) -> str | None:
        """The next key ('a', 'up', 'enter', ...) or None if none came within ``timeout`` s."""
        ...


class ScriptedKeys:
    """Keys from a list, for tests. ``None`` entries mean "no key this time"."""

    def __init__(self, keys: Iterable[str | None]) -> None:
        self._keys = deque(keys)

    def get(self, timeout: float) -> str | None:
        if not self._keys:
            raise RuntimeError("ScriptedKeys ran out of keys")
        return self._keys.popleft()

    @property
    def remaining(self) -> int:
        return len(self._keys)


_ESCAPES = {"[A": "up", "[B": "down", "[C": "right", "[D": "left", "OA": "up", "OB": "down",
            "OC": "right", "OD": "left"}  # fmt: skip


class TerminalError(RuntimeError):
    """Keyboard input needs a terminal and there is none."""


class TerminalKeys:
    """Raw key presses from a terminal (works over SSH; no window). A context manager.

    Arrow keys come as 'up' / 'down' / 'left' / 'right', Enter as 'enter', Space as 'space'.
    """

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stdin
        self._fd = self.stream.fileno()
        self._saved: Any = None

    def __enter__(self) -> TerminalKeys:
        import termios
        import tty

        if not os.isatty(self._fd):
            raise TerminalError(
                "interactive recording needs a terminal (stdin is not a tty); over SSH use"
                " `ssh -t`, or run `ivs-collect sim` for the scripted supervisor"
            )
        self._saved = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)
        return self

    def __exit__(self, *exc: object) -> None:
        import termios

        if self._saved is not None:
            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
            self._saved = None

    def _read(self, timeout: float) -> str | None:
        ready, _, _ = select.select([self._fd], [], [], max(0.0, timeout))
        return os.read(self._fd, 1).decode(errors="replace") if ready else None

    def get(self, timeout: float) -> str | None:
        ch = self._read(timeout)
        if ch is None:
            return None
        if ch == "\x1b":
            seq = (self._read(0.01) or "") + (self._read(0.01) or "")
            return _ESCAPES.get(seq, "escape")
        if ch in ("\r", "\n"):
            return "enter"
        if ch == " ":
            return "space"
        if ch == "\x03":
            return "quit"
        return ch


# ----------------------------------------------------------------------------------------------
# Keyboard teleop on the simulator

HELP = (
    "keys: arrows/wasd move ({step} mm, shift = x5: WASD), enter/space end the demonstration, "
    "p pause/resume, r redo, q quit | after a demo: a/enter accept, r redo, q quit"
)
_MOVES = {"up": (0, 1), "down": (0, -1), "left": (-1, 0), "right": (1, 0),
          "w": (0, 1), "s": (0, -1), "a": (-1, 0), "d": (1, 0)}  # fmt: skip


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB frame to ``path`` atomically (viewers never see half a file)."""
    import cv2

    tmp = path.with_name(f".{path.name}.tmp.png")
    cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1]))
    replace_into(tmp, path)


class KeyboardTeleop:
    """Move the simulated tool with the keyboard; see the scene in a PNG (`view_png`)."""

    def __init__(
        self,
        keys: KeySource,
        *,
        user: str | None = None,
        step_mm: float = 0.5,
        view_png: Path | None = None,
        view_every_s: float = 0.2,
        out: TextIO | None = None,
    ) -> None:
        self.keys = keys
        self.name = f"teleop:{user or os.environ.get('USER', 'operator')}"
        self.step_mm = step_mm
        self.view_png = Path(view_png) if view_png else None
        self.view_every_s = view_every_s
        self.out = out
        self.backend: Any = None
        self._last_view = -math.inf
        self._paused = False

    def _say(self, text: str) -> None:
        if self.out is not None:
            print(text, file=self.out, flush=True)

    def start(self, scene: Scene, backend: Any) -> Event | None:
        self.backend = backend
        self._paused = False
        self._say(HELP.format(step=self.step_mm))
        self._view(force=True)
        return None

    def _view(self, force: bool = False) -> None:
        if self.view_png is None:
            return
        now = time.monotonic()
        if force or now - self._last_view >= self.view_every_s:
            write_png(self.view_png, self.backend.latest_rgb())
            self._last_view = now

    def act(self, now: float) -> Event | None:
        key = self.keys.get(0.0)
        self._view()
        if key is None:
            return None
        if key in ("q", "Q", "quit"):
            return Event.QUIT
        if key in ("p", "P"):
            self._paused = not self._paused
            self._say("paused (p resumes)" if self._paused else "resumed")
            return Event.PAUSE if self._paused else Event.RESUME
        if self._paused:
            return None
        if key in ("enter", "space"):
            return Event.END
        if key in ("r", "R"):
            self._say("redo: discarded, restarting this trial")
            return Event.REDO
        move = _MOVES.get(key.lower())
        if move is not None:
            k = 5.0 if key.isupper() else 1.0
            self.backend.move_by(move[0] * self.step_mm * k, move[1] * self.step_mm * k)
        return None

    def review(self, scene: Scene, frames: int) -> Verdict:
        return _ask_verdict(self.keys, self._say, frames)


def _ask_verdict(keys: KeySource, say: Any, frames: int) -> Verdict:
    say(f"recorded {frames} frames: a/enter accept, r redo, q quit")
    while True:
        key = keys.get(0.5)
        if key in ("a", "enter"):
            return Verdict.ACCEPT
        if key == "r":
            return Verdict.REDO
        if key in ("q", "quit"):
            return Verdict.QUIT


# ----------------------------------------------------------------------------------------------
# dVRK: the console moves the arm, we only segment


class ConsoleRecorder:
    """Segments demonstrations on the dVRK with keys; the surgeon console moves the arm."""

    def __init__(self, keys: KeySource, *, user: str | None = None, out: TextIO | None = None):
        self.keys = keys
        self.name = f"dvrk-console:{user or os.environ.get('USER', 'surgeon')}"
        self.out = out
        self._paused = False

    def _say(self, text: str) -> None:
        if self.out is not None:
            print(text, file=self.out, flush=True)

    def start(self, scene: Scene, backend: Any) -> Event | None:
        """Wait until the surgeon has set the scene up and presses space (or enter)."""
        self._paused = False
        self._say(f"set up: {scene.description}  (q quits)")
        while True:
            key = self.keys.get(0.5)
            if key in ("space", "enter"):
                break
            if key in ("q", "quit"):
                return Event.QUIT
        self._say("recording: correct with the console; enter/space ends, p pause, r redo, q quit")
        return None

    def act(self, now: float) -> Event | None:
        key = self.keys.get(0.0)
        if key in ("q", "quit"):
            return Event.QUIT
        if key == "p":
            self._paused = not self._paused
            return Event.PAUSE if self._paused else Event.RESUME
        if key in ("enter", "space") and not self._paused:
            return Event.END
        if key == "r":
            return Event.REDO
        return None

    def review(self, scene: Scene, frames: int) -> Verdict:
        return _ask_verdict(self.keys, self._say, frames)


@contextlib.contextmanager
def no_keys() -> Any:
    """A context manager yielding nothing: for operators that need no keyboard."""
    yield None
