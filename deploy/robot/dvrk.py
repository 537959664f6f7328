"""The dVRK as a ``deploy.core.interfaces.Robot``, through the crtk / dvrk Python API.

The connection itself (crtk import, ral, psm, frame mapping) is ``deploy.robot.dvrk_connection``.

crtk, dvrk and PyKDL are imported only when ``DvrkRobot.connect()`` runs without injected
modules; if they are missing the error says what to install. Tests inject
``deploy.robot.fake_dvrk.FakeDvrk`` instead, so the same adapter code runs in CI.

Frames. IVS works in the *robot frame* of the board: x, y in mm (the frame the camera's
world->pixel affine and the demo store use), roll of the jaws about the vertical in rad. The PSM
takes Cartesian frames in its base frame in metres. The mapping (``DvrkConfig``) is::

    p_psm[x, y] = origin_m + 1e-3 * axes @ [x_mm, y_mm]      (axes: orthonormal 2x2)
    p_psm[z]    = z_travel_m or z_grasp_m                     (fixed heights, never free)
    M_psm       = RotZ(s * (roll + roll_offset_rad)) * RPY(*tool_rpy0),   s = det(axes) = +-1

``tool_rpy0`` is the tool orientation at roll 0 (shaft vertical, jaws along robot x), and
``roll`` rotates about the PSM base's vertical. Read back, ``roll`` is recovered from
``M_psm * RPY(*tool_rpy0)^-1``. Register ``origin_m``/``axes``/heights once per setup (touch
three board corners with the tool and read ``setpoint_cp``).

Motion (all non-blocking, as the Robot protocol asks):

- every target is clipped to the workspace (``x_limits_mm``, ``y_limits_mm``, ``roll_limits_rad``)
  and to ``max_move_mm`` from the current setpoint, *here*, at the actuator boundary;
- every move, the corrective steps, the long travel moves and the vertical ones alike, is a
  straight Cartesian line interpolated in a thread that sends ``servo_cp`` at ``servo_hz``
  (200 Hz: each setpoint a few hundredths of a mm from the last). Not ``move_cp``: the console
  plans it in joint space, and on the RCM arm a straight move at one height then sags towards
  the RCM (about 12 mm below the line over 100 mm at 100 mm from it), into the blocks;
- a move waits for a jaw that is still moving before its first ``servo_cp`` (a ``servo_cp``
  freezes a moving jaw where it is);
- ``hold()`` stops the interpolator and re-sends the current setpoint with ``servo_cp``;
- jaws use ``psm.jaw.open(angle=...)`` / ``psm.jaw.close()``; their move handle is polled until
  it says done, then dropped (crtk's handles raise ``RuntimeWarning`` when polled 30 s after
  the command: one that expired counts as done);
- nothing is sent while the arm is not enabled and homed (the console drops such commands and
  says so only in its GUI): the command raises ``DvrkRefused`` instead.

First contact (docs/DEPLOY.md): ``connect`` waits for the arm's first messages (getters raise
before them), enables and homes, waits for a setpoint whose stamp is not 0 (dVRK 2.4 stamps
invalid data 0), and refuses an arm whose tool is not inserted past the cannula
(``CANNULA_INSERTION_M`` on the insertion joint; the console refuses Cartesian commands
before it).

The last line of defence (docs/DEPLOY.md, "Safety at the adapter"), whatever the caller passes:

- every frame that moves the arm (``move_cp``, each ``servo_cp`` of the interpolator, in its
  thread too) must be finite and inside the workspace box (``PsmWorkspace``: the x/y limits
  mapped through the frame map, z between the two heights, each plus 1 mm); a non-finite or
  non-numeric target, a frame outside the box or a jaw angle outside
  ``JAW_OPEN_RANGE_RAD`` is refused: the arm holds and ``DvrkRefused`` (a ``DvrkError`` and a
  ``ValueError``) says why in one line; a refusal in the interpolator stops it for good
  (every later command raises until reconnected);
- the ``setpoint_cp`` readback is checked on every read: it must be a finite frame with a
  stamp that is not 0, within ``small_move_mm`` of where the adapter last put the setpoint (an
  arm that does not follow its commands ends there too); else ``commanded_pose`` and every
  command raise ``DvrkReadbackError`` after a hold;
- ``hold()`` sends the checked readback (no motion), or, when it is bad, the last known-good
  setpoint: the readback at connect (which must be finite, or ``connect`` refuses), a readback
  that passed its check, or a ``servo_cp`` the adapter validated and sent. It never echoes a
  bad readback and never raises for one (it logs it and counts it in ``refusals``).

An arm that starts outside the box (after homing, say) is only held until it is brought in
by hand (teleop): every interpolated setpoint must lie inside the box.

Both crtk return conventions are handled: crtk 1.4 getters return ``(value, t)`` tuples, older
ROS 2 forks the bare value.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from deploy.core.interfaces import Pose
from deploy.robot.dvrk_connection import (  # noqa: F401
    INSTALL_HINT,
    JAW_OPEN_RANGE_RAD,
    DvrkConfig,
    DvrkConfigError,
    DvrkConnection,
    DvrkError,
    DvrkStateError,
    DvrkUnavailableError,
    PsmMapping,
    PsmWorkspace,
    _is_number,
    _wrap_angle,
    crtk_stamped,
    crtk_value,
    dvrk_config_from_dict,
    frame_arrays,
    frame_problem,
    import_dvrk_modules,
    load_dvrk_config,
)

log = logging.getLogger(__name__)

#: the insertion (joint 3 of the PSM, m) below which the console refuses Cartesian control:
#: the tool must be past the cannula (sawIntuitiveResearchKit's ``PSMOutsideCannula``)
CANNULA_INSERTION_M = 0.050


class _ServoInterpolator:
    """Sends ``servo_cp`` setpoints along a straight segment at a fixed rate, in its own thread
    (or stepped by hand with ``step`` when ``threaded`` is False, for tests)."""

    def __init__(
        self,
        send: Callable[[np.ndarray], None],
        hz: float,
        time_fn: Callable[[], float],
        threaded: bool,
        wait_for: Callable[[], bool] = lambda: False,
    ) -> None:
        self._send = send
        self._wait_for = wait_for  # True while the segment may not start (a jaw still moving)
        self.period = 1.0 / hz
        self._time = time_fn
        self._lock = threading.Lock()
        self._segment: tuple[np.ndarray, np.ndarray, float, float] | None = None
        self._started = False
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="dvrk-servo", daemon=True)
            self._thread.start()

    @property
    def busy(self) -> bool:
        return self._segment is not None

    def start(self, start: np.ndarray, goal: np.ndarray, duration: float) -> None:
        """Interpolate from ``start`` to ``goal`` (x mm, y mm, roll, z m) over ``duration`` s."""
        with self._lock:
            self._segment = (start.copy(), goal.copy(), self._time(), max(duration, self.period))
            self._started = False
        self._wake.set()

    def cancel(self) -> None:
        """Stop sending; once this returns no further servo_cp comes from the interpolator."""
        with self._lock:
            self._segment = None

    def step(self, now: float | None = None) -> bool:
        """Send the setpoint for ``now``; return whether the segment is still running."""
        with self._lock:
            seg = self._segment
            if seg is None:
                return False
            start, goal, t0, duration = seg
            t = self._time() if now is None else now
            if not self._started:
                if self._wait_for():  # not started yet: wait (the clock of the segment too)
                    self._segment = (start, goal, t, duration)
                    return True
                self._started = True
            a = min(1.0, max(0.0, (t - t0) / duration))
            try:
                self._send(start + (goal - start) * a)
            except BaseException as e:  # a refused setpoint stops the segment for good
                self._segment = None
                self.error = e
                raise
            if a >= 1.0:
                self._segment = None
            return self._segment is not None

    def close(self) -> None:
        self.cancel()
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            if self._segment is None:
                self._wake.wait(0.05)
                self._wake.clear()
                next_t = time.monotonic()
                continue
            try:
                self.step()
            except Exception as e:  # never let the thread die silently
                self.error = e
                if isinstance(e, DvrkError):  # a refusal, already logged with its reason
                    log.error("servo_cp interpolation stopped: %s", e)
                else:
                    log.exception("servo_cp interpolation failed; stopping it")
                self.cancel()
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()


class DvrkRefused(DvrkError, ValueError):
    """The adapter refused a command (a bad target, a frame outside the workspace box, a bad
    jaw angle) and held instead. Also a ``ValueError``: a bad target always raised one."""


class DvrkReadbackError(DvrkError):
    """The ``setpoint_cp`` readback is not finite, or jumped away from where the adapter put
    the setpoint; the adapter held at the last known-good setpoint."""


class DvrkRobot:
    """A dVRK PSM seen as ``deploy.core.interfaces.Robot``.

    Args:
        cfg: arm name, frame mapping, heights and limits.
        modules: an object with ``crtk``, ``dvrk`` and ``PyKDL`` attributes (e.g.
            ``deploy.robot.fake_dvrk.FakeDvrk``); None imports the real ones at ``connect()``.
        threaded: run the servo_cp interpolator in a thread (False: call ``servo_step`` by hand).
        time_fn: time source of the interpolator (``time.monotonic``).
    """

    def __init__(
        self,
        cfg: DvrkConfig = DvrkConfig(),
        modules: Any = None,
        threaded: bool = True,
        time_fn: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self._modules = modules
        self._threaded = threaded
        self._time = time_fn
        self._link: DvrkConnection | None = None
        self.ral: Any = None
        self.psm: Any = None
        self._map: PsmMapping | None = None
        self._interp: _ServoInterpolator | None = None
        self._jaw_handle: Any = None
        self._z = cfg.z_travel_m
        self._down = False
        self._jaw_is_open = False
        self.clips = {"workspace": 0, "move_length": 0, "speed": 0}
        #: the box every frame that moves the arm must lie in (PSM base frame, m)
        self.box = PsmWorkspace(cfg)
        #: commands refused (and held instead), by kind; the last refusal's message
        self.refusals = {"target": 0, "frame": 0, "readback": 0, "jaw": 0, "state": 0}
        self.last_refusal: str | None = None
        # The last known-good setpoint (a frame the adapter validated: the readback at connect,
        # a readback that passed its check, a servo_cp / hold it sent).
        self._state = threading.Lock()
        self._good: Any = None
        self._good_p: np.ndarray | None = None

    # --- connection ----------------------------------------------------------------------
    def connect(self) -> None:
        """Create the ral and psm, check connections and wait for the arm's first messages,
        enable and home, read the setpoint (a finite frame with a valid stamp: the first
        known-good setpoint), check the tool is past the cannula. Does not move the tool."""
        cfg = self.cfg
        link = DvrkConnection(cfg, self._modules)
        link.connect()
        self._link, self.ral, self.psm, self._map = link, link.ral, link.psm, link.mapping
        mods = link.modules
        if not self.psm.enable(cfg.timeout_s):
            raise DvrkError(
                f"{cfg.arm}: could not enable within {cfg.timeout_s} s (power, e-stop?)"
            )
        if cfg.home_on_connect and not self.psm.home(cfg.timeout_s):
            raise DvrkError(f"{cfg.arm}: could not home within {cfg.timeout_s} s")
        try:  # valid data (a stamp that is not 0) comes once the arm is homed
            link.wait_for_data(("setpoint_cp",))
        except DvrkStateError as e:
            raise DvrkError(f"{e}; not commanding an arm whose setpoint is unknown") from None
        frame = crtk_value(self.psm.setpoint_cp())
        why = frame_problem(frame)
        if why is not None:
            raise DvrkError(
                f"{cfg.arm}: the setpoint_cp read at connect is unusable ({why}); not "
                "commanding an arm whose setpoint is unknown"
            )
        self._check_insertion()
        self._known_good(frame)
        pose, z = self._map.from_psm(frame)
        self._z = z
        self._down = abs(z - cfg.z_grasp_m) < abs(z - cfg.z_travel_m)
        self._interp = _ServoInterpolator(
            self._send_servo, cfg.servo_hz, self._time, self._threaded, self._jaw_moving
        )
        outside = self.box.problem(frame)
        if outside is not None:
            log.warning(
                "dVRK %s starts outside the workspace (%s): it is only held until brought in "
                "by hand",
                cfg.arm,
                outside,
            )
        log.info(
            "dVRK %s connected (%s, ROS %d): setpoint (%.2f, %.2f) mm, roll %.3f, z %.4f m",
            cfg.arm,
            getattr(mods.crtk, "__name__", "crtk"),
            link.ros_version,
            pose.x,
            pose.y,
            pose.roll,
            z,
        )

    def _check_insertion(self) -> None:
        """Refuse an arm whose tool is not past the cannula: the console refuses Cartesian
        commands then (it says so in its GUI only) and every move would just time out."""
        getter = getattr(self.psm, "setpoint_js", None)
        if not callable(getter):
            return
        try:
            q = np.asarray(crtk_value(getter()), dtype=float).ravel()
        except (TimeoutError, RuntimeWarning, TypeError, ValueError) as e:
            log.warning("%s: setpoint_js unreadable (%s): insertion not checked", self.cfg.arm, e)
            return
        if q.size >= 3 and math.isfinite(q[2]) and q[2] < CANNULA_INSERTION_M:
            raise DvrkError(
                f"{self.cfg.arm}: the tool is inserted {1e3 * q[2]:.1f} mm, short of the "
                f"cannula ({1e3 * CANNULA_INSERTION_M:.0f} mm): the console refuses Cartesian "
                "commands until the tool is past it; insert it (the console's GUI, or "
                "psm.insert_jp) and connect again"
            )

    def disconnect(self) -> None:
        """Hold, stop the interpolator and drop the connection (ROS itself is left running:
        ``DvrkConnection.disconnect``)."""
        if self.psm is None:
            return
        try:
            self.hold()
        finally:
            if self._interp is not None:
                self._interp.close()
                self._interp = None
            self._link.disconnect()
            self.psm = None
            log.info("dVRK %s disconnected", self.cfg.arm)

    def __enter__(self) -> DvrkRobot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # --- Robot protocol -------------------------------------------------------------------
    def move_to(self, pose: Pose, speed: float | None = None) -> Pose:
        """Start a straight move of the setpoint to ``pose`` (clipped); return the applied
        target. A non-finite or non-numeric target or speed, a bad readback, an arm that is
        not ready or a frame outside the workspace box is refused: the arm holds and
        ``DvrkError`` says why."""
        psm, mapping, interp = self._ready("move_to")
        cfg = self.cfg
        values = (pose.x, pose.y, pose.roll)
        if not all(_is_number(v) and math.isfinite(v) for v in values):
            raise self._refuse(
                "target", f"{cfg.arm}: refused a non-finite or non-numeric target {pose}"
            )
        pose = Pose(*(float(v) for v in values))
        v = self._speed(speed)
        cur, z_now = self._checked_setpoint()
        target = self._clip(cur, pose)
        # roll goes the short way round; the arm gets the same angle modulo 2 pi
        roll_goal = cur.roll + _wrap_angle(target.roll - cur.roll)
        self._interpolate(
            np.array([cur.x, cur.y, cur.roll, z_now]),
            np.array([target.x, target.y, roll_goal, self._z]),
            v,
        )
        return target

    def set_height(self, down: bool) -> None:
        """Start a vertical move to the grasp (True) or travel (False) height."""
        self._ready("set_height")
        z = self.cfg.z_grasp_m if down else self.cfg.z_travel_m
        cur, z_now = self._checked_setpoint()
        self._interpolate(
            np.array([cur.x, cur.y, cur.roll, z_now]),
            np.array([cur.x, cur.y, cur.roll, z], dtype=float),
            self._speed(None),
        )
        self._z = float(z)
        self._down = bool(down)

    def set_jaw(self, open: bool) -> None:
        psm, _, _ = self._ready("set_jaw")
        if open:
            angle = self.cfg.jaw_open_rad
            lo, hi = JAW_OPEN_RANGE_RAD
            if not (_is_number(angle) and math.isfinite(angle) and lo <= angle <= hi):
                raise self._refuse(
                    "jaw",
                    f"{self.cfg.arm}: refused jaw.open: the angle {angle!r} rad is not in "
                    f"[{lo:g}, {hi:.4f}]",
                )
            self._jaw_handle = psm.jaw.open(angle=float(angle))
        else:
            self._jaw_handle = psm.jaw.close()
        self._jaw_is_open = bool(open)

    def hold(self) -> None:
        """Stop where the setpoint is now (interpolation cancelled).

        Sends ``servo_cp`` with the setpoint readback if it passes its check (no motion), else
        with the last known-good setpoint: never a non-finite or jumped readback. A bad
        readback is logged and counted in ``refusals``; ``commanded_pose`` raises on it. An arm
        that is not enabled and homed is sent nothing (the console would drop it)."""
        if self.psm is None:
            return
        if self._interp is not None:
            self._interp.cancel()
        why = self._not_ready()
        if why is not None:
            log.error("hold: %s: %s; nothing sent", self.cfg.arm, why)
            return
        try:
            frame = self._read_setpoint()[0]
        except Exception as e:  # a bad readback, or a getter that failed: not where to hold
            frame = self._good
            self.refusals["readback"] += 1
            self.last_refusal = str(e)
            log.error("hold: %s; holding at the last known-good setpoint instead", e)
        if frame is None:  # never connected far enough to know one
            log.error("hold: no known-good setpoint to hold at; nothing sent")
            return
        self.psm.servo_cp(frame)
        self._known_good(frame)

    def is_busy(self) -> bool:
        if self.psm is None:
            return False
        if self._interp is not None and self._interp.busy:
            return True
        return self._jaw_moving()

    def commanded_pose(self) -> Pose:
        """The setpoint readback in the robot frame; a bad readback (non-finite, jumped from
        its expected path) raises ``DvrkReadbackError`` after a hold."""
        return self._checked_setpoint()[0]

    def encoder_pose(self) -> Pose:
        self._ready()
        assert self._map is not None
        frame = crtk_value(self.psm.measured_cp())
        why = frame_problem(frame)
        if why is not None:
            raise self._refuse("readback", f"{self.cfg.arm}: measured_cp readback refused: {why}")
        return self._map.from_psm(frame)[0]

    def jaw_open(self) -> bool:
        return self._jaw_is_open

    def is_down(self) -> bool:
        return self._down

    # --- extras ----------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """Measured joint positions (rad / m) from ``measured_js``, either convention."""
        self._ready()
        return np.asarray(crtk_value(self.psm.measured_js()), dtype=float)

    def jaw_angle(self) -> float:
        """The measured jaw opening (rad) from ``psm.jaw.measured_js``, either convention.
        Jaws closed on a block wall stay open by the wall's width; closed on nothing they go
        past zero."""
        self._ready()
        return float(np.asarray(crtk_value(self.psm.jaw.measured_js()), dtype=float).ravel()[0])

    def servo_step(self, now: float | None = None) -> bool:
        """Advance the interpolator by hand (``threaded=False``); True while still moving."""
        if self.psm is None or self._interp is None:
            raise RuntimeError("DvrkRobot is not connected; call connect() first")
        return self._interp.step(now)  # each send checks the box and the arm's state

    # --- internals -------------------------------------------------------------------------
    def _ready(self, what: str = "command") -> tuple[Any, PsmMapping, _ServoInterpolator]:
        if self.psm is None or self._map is None or self._interp is None:
            raise RuntimeError("DvrkRobot is not connected; call connect() first")
        if self._interp.error is not None:
            raise DvrkError(f"servo interpolation failed: {self._interp.error}")
        why = self._not_ready()
        if why is not None:
            raise self._refuse("state", f"{self.cfg.arm}: refused {what}: {why}")
        return self.psm, self._map, self._interp

    def _not_ready(self) -> str | None:
        """Why the console would drop a command now (not enabled, not homed), or None."""
        psm = self.psm
        for name, state in (("enabled", "is_enabled"), ("homed", "is_homed")):
            probe = getattr(psm, state, None)
            if callable(probe) and not probe():
                return (
                    f"the arm is not {name} (the console drops commands then): enable and "
                    "home it in the console, then connect again"
                )
        return None

    def _jaw_moving(self) -> bool:
        """Whether the last jaw command is still running. A finished handle is dropped; one
        that crtk says is past its timeout (``RuntimeWarning``) counts as finished."""
        handle = self._jaw_handle
        if handle is None:
            return False
        try:
            busy = bool(handle.is_busy())
        except RuntimeWarning as e:
            log.debug("%s: jaw handle expired (%s): done", self.cfg.arm, e)
            busy = False
        if not busy:
            self._jaw_handle = None
        return busy

    def _speed(self, speed: float | None) -> float:
        cfg = self.cfg
        v = cfg.default_speed_mm_s if speed is None else speed
        if not (_is_number(v) and math.isfinite(v) and v > 0):
            raise self._refuse(
                "target", f"{cfg.arm}: refused the speed {speed!r}: it must be positive"
            )
        v = float(v)
        if v > cfg.max_speed_mm_s:
            self.clips["speed"] += 1
            v = cfg.max_speed_mm_s
        return v

    def _interpolate(self, start: np.ndarray, goal: np.ndarray, speed_mm_s: float) -> None:
        """Start the straight line ``start`` -> ``goal`` (x mm, y mm, roll, z m) at
        ``speed_mm_s`` (roll at ``roll_speed_rad_s``), both ends checked against the box."""
        assert self._map is not None and self._interp is not None
        cfg = self.cfg
        duration = max(
            float(np.hypot(*(goal[:2] - start[:2]))) / speed_mm_s,
            abs(float(goal[3] - start[3])) * 1e3 / speed_mm_s,
            abs(float(goal[2] - start[2])) / cfg.roll_speed_rad_s,
        )
        for state in (start, goal):  # the box is convex: every setpoint between is inside
            self._check_frame("servo_cp", self._map.to_psm(*state))
        self._interp.start(start, goal, duration)

    def _refuse(self, kind: str, message: str) -> DvrkError:
        """Count and log a refusal, hold, and return the error for the caller to raise."""
        self.refusals[kind] += 1
        self.last_refusal = message
        log.error("%s; holding", message)
        try:
            self.hold()
        except Exception:  # the refusal is the error to report; the hold's is logged
            log.exception("hold after a refusal failed")
        return DvrkReadbackError(message) if kind == "readback" else DvrkRefused(message)

    def _known_good(self, frame: Any) -> None:
        """Record ``frame`` as the last known-good setpoint, and as where the setpoint stays."""
        p, _ = frame_arrays(frame)
        with self._state:
            self._good, self._good_p = frame, p

    def _read_setpoint(self) -> tuple[Any, Pose, float]:
        """The setpoint readback, checked: a finite frame with a stamp that is not 0, within
        ``small_move_mm`` of the last known-good setpoint. Raises ``DvrkReadbackError``;
        never holds."""
        if self.psm is None or self._map is None:
            raise RuntimeError("DvrkRobot is not connected; call connect() first")
        cfg = self.cfg
        try:
            frame, stamp = crtk_stamped(self.psm.setpoint_cp())
        except (TimeoutError, RuntimeWarning) as e:  # no message for crtk's timeout: stale
            raise DvrkReadbackError(
                f"{cfg.arm}: setpoint_cp readback refused: no fresh message ({e})"
            ) from None
        why = frame_problem(frame)
        if why is None and stamp == 0.0:
            why = "stamped 0, the console's mark of invalid data (is the arm still homed?)"
        if why is None:
            p, _ = frame_arrays(frame)
            with self._state:
                good = self._good_p
            if good is not None:
                d_mm = 1e3 * float(np.linalg.norm(p - good))
                if d_mm > cfg.small_move_mm:
                    why = (
                        f"{d_mm:.1f} mm from where the adapter last put the setpoint (more "
                        f"than small_move_mm = {cfg.small_move_mm:g} mm): the arm is not "
                        "following its commands (dropped by the console?) or the readback "
                        "glitched"
                    )
                else:
                    with self._state:
                        self._good, self._good_p = frame, p
        if why is not None:
            raise DvrkReadbackError(f"{cfg.arm}: setpoint_cp readback refused: {why}")
        pose, z = self._map.from_psm(frame)
        return frame, pose, z

    def _checked_setpoint(self) -> tuple[Pose, float]:
        """``_read_setpoint`` for a command or a query: a bad readback holds, then raises."""
        try:
            _, pose, z = self._read_setpoint()
        except DvrkReadbackError as e:
            raise self._refuse("readback", str(e)) from None
        return pose, z

    def _check_frame(self, kind: str, frame: Any) -> None:
        """Refuse (hold, raise ``DvrkRefused``) a frame outside the workspace box."""
        why = self.box.problem(frame)
        if why is not None:
            raise self._refuse("frame", f"{self.cfg.arm}: refused {kind}: {why}")

    def _send_servo(self, state: np.ndarray) -> None:
        """The interpolator's send (called with its lock held: a refusal holds at the last
        known-good setpoint directly, then raises into the interpolator, which stops)."""
        assert self._map is not None
        frame = self._map.to_psm(state[0], state[1], state[2], state[3])
        why = self.box.problem(frame) or self._not_ready()
        if why is not None:
            message = f"{self.cfg.arm}: refused servo_cp: {why}"
            self.refusals["frame"] += 1
            self.last_refusal = message
            log.error("%s; holding", message)
            if self._good is not None and self._not_ready() is None:
                self.psm.servo_cp(self._good)
                self._known_good(self._good)
            raise DvrkRefused(message)
        self.psm.servo_cp(frame)
        self._known_good(frame)

    def _clip(self, cur: Pose, pose: Pose) -> Pose:
        cfg = self.cfg
        x = min(max(pose.x, cfg.x_limits_mm[0]), cfg.x_limits_mm[1])
        y = min(max(pose.y, cfg.y_limits_mm[0]), cfg.y_limits_mm[1])
        roll = min(max(pose.roll, cfg.roll_limits_rad[0]), cfg.roll_limits_rad[1])
        if (x, y, roll) != (pose.x, pose.y, pose.roll):
            self.clips["workspace"] += 1
            log.warning("target %s clipped to the workspace: (%.2f, %.2f, %.3f)", pose, x, y, roll)
        d = np.array([x - cur.x, y - cur.y])
        n = float(np.linalg.norm(d))
        if n > cfg.max_move_mm:
            self.clips["move_length"] += 1
            x, y = (np.array([cur.x, cur.y]) + d * (cfg.max_move_mm / n)).tolist()
            log.warning("move of %.1f mm shortened to %.1f mm", n, cfg.max_move_mm)
        return Pose(float(x), float(y), float(roll))
