"""The session's robot as its jobs see it: a motion gate in front of the backend's robot.

- Motion (``move_to``, ``set_height``, ``set_jaw``) passes only from the thread of the job that
  opened the gate, and only until that job's abort event is set: after an abort, or from a
  worker that was given up and comes back late, a motion call raises ``Aborted`` and never
  reaches the arm.
- ``hold()`` passes from any thread at any time. It takes the gate's lock so that it is not
  interleaved with a motion call of the job thread, but waits at most ``HOLD_LOCK_S`` for it: a
  driver call that blocks inside the gate cannot delay the hold.
- The gate records the jaw commands of the running job (``jaw_log``, ``closed_last``): what the
  session's belief of the jaws follows.

Everything else (``is_busy``, ``commanded_pose``, ``jaw_open`` ...) is passed through.
"""

from __future__ import annotations

import threading
from typing import Any

#: Longest ``hold()`` waits for a motion call of the job thread to finish first.
HOLD_LOCK_S = 0.05


class Aborted(RuntimeError):
    """The current job was aborted; the robot holds."""


class MotionGate:
    """Wraps ``robot``; see the module docstring."""

    def __init__(self, robot: Any) -> None:
        self.robot = robot
        self._lock = threading.Lock()
        self._owner: int | None = None
        self._abort: threading.Event | None = None
        self.jaw_log: list[bool] = []  # the running job's jaw commands (True: open)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.robot, name)

    # --- ownership -------------------------------------------------------------------------
    def open(self, abort: threading.Event) -> None:
        """The calling thread's job may move the arm until ``abort`` is set."""
        with self._lock:
            self._owner, self._abort = threading.get_ident(), abort
            self.jaw_log = []

    def close(self) -> None:
        """The job has ended (only its own thread can close the gate it opened)."""
        with self._lock:
            if self._owner == threading.get_ident():
                self._owner, self._abort = None, None

    def revoke(self) -> None:
        """No thread may move the arm until the next ``open`` (shutdown). Like ``hold()``, it
        waits at most ``HOLD_LOCK_S`` for a motion call that blocks inside the gate."""
        got = self._lock.acquire(timeout=HOLD_LOCK_S)
        try:
            self._owner, self._abort = None, None
        finally:
            if got:
                self._lock.release()

    def _check(self) -> None:
        if self._owner != threading.get_ident():
            raise Aborted("motion refused: this thread's job is no longer the running one")
        if self._abort is not None and self._abort.is_set():
            raise Aborted("motion refused: the job was aborted")

    @property
    def closed_last(self) -> bool:
        """Whether the running (or last) job's last jaw command was a close: the jaws may hold
        a block. A job that commanded no jaw leaves them as they were (a backend's
        ``jaw_open()`` is not a measurement on every backend, so it is not asked)."""
        return bool(self.jaw_log) and not self.jaw_log[-1]

    # --- motion ----------------------------------------------------------------------------
    def move_to(self, pose: Any, speed: float | None = None) -> Any:
        with self._lock:
            self._check()
            return self.robot.move_to(pose, speed)

    def set_height(self, down: bool) -> None:
        with self._lock:
            self._check()
            self.robot.set_height(down)

    def set_jaw(self, open: bool) -> None:
        with self._lock:
            self._check()
            self.jaw_log.append(bool(open))  # counted as commanded even if the call then fails
            self.robot.set_jaw(open)

    def hold(self) -> None:
        got = self._lock.acquire(timeout=HOLD_LOCK_S)
        try:
            self.robot.hold()
        finally:
            if got:
                self._lock.release()
