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
- moves up to ``small_move_mm`` (the corrective steps) are interpolated in a thread that sends
  ``servo_cp`` at ``servo_hz`` (200 Hz: each setpoint is a few hundredths of a mm from the last,
  reachable within one 1 kHz servo tick); longer moves use ``move_cp`` without waiting;
- ``hold()`` stops the interpolator and re-sends the current setpoint with ``servo_cp``, which
  also preempts a running ``move_cp`` trajectory;
- jaws use ``psm.jaw.open(angle=...)`` / ``psm.jaw.close()``.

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
    DvrkConfig,
    DvrkConnection,
    DvrkError,
    DvrkUnavailableError,
    PsmMapping,
    _wrap_angle,
    crtk_value,
    dvrk_config_from_dict,
    import_dvrk_modules,
    load_dvrk_config,
)

log = logging.getLogger(__name__)


class _ServoInterpolator:
    """Sends ``servo_cp`` setpoints along a straight segment at a fixed rate, in its own thread
    (or stepped by hand with ``step`` when ``threaded`` is False, for tests)."""

    def __init__(
        self,
        send: Callable[[np.ndarray], None],
        hz: float,
        time_fn: Callable[[], float],
        threaded: bool,
    ) -> None:
        self._send = send
        self.period = 1.0 / hz
        self._time = time_fn
        self._lock = threading.Lock()
        self._segment: tuple[np.ndarray, np.ndarray, float, float] | None = None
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
            a = min(1.0, max(0.0, (t - t0) / duration))
            self._send(start + (goal - start) * a)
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
                log.exception("servo_cp interpolation failed; stopping it")
                self.cancel()
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()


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
        self._move_handle: Any = None
        self._jaw_handle: Any = None
        self._z = cfg.z_travel_m
        self._down = False
        self._jaw_is_open = False
        self.clips = {"workspace": 0, "move_length": 0, "speed": 0}

    # --- connection ----------------------------------------------------------------------
    def connect(self) -> None:
        """Create the ral and psm, check connections, enable and home. Does not move the tool."""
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
        pose, z = self._setpoint()
        self._z = z
        self._down = abs(z - cfg.z_grasp_m) < abs(z - cfg.z_travel_m)
        self._interp = _ServoInterpolator(
            self._send_servo, cfg.servo_hz, self._time, self._threaded
        )
        log.info(
            "dVRK %s connected (%s): setpoint (%.2f, %.2f) mm, roll %.3f, z %.4f m",
            cfg.arm,
            getattr(mods.crtk, "__name__", "crtk"),
            pose.x,
            pose.y,
            pose.roll,
            z,
        )

    def disconnect(self) -> None:
        """Hold, stop the interpolator and shut the ral down."""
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
        """Start a move of the setpoint to ``pose`` (clipped); return the applied target."""
        psm, mapping, interp = self._ready()
        cfg = self.cfg
        if not all(math.isfinite(v) for v in (pose.x, pose.y, pose.roll)):
            raise ValueError(f"refusing a non-finite target {pose}")
        cur, z_now = self._setpoint()
        target = self._clip(cur, pose)
        dist = math.hypot(target.x - cur.x, target.y - cur.y)
        if dist <= cfg.small_move_mm:
            v = cfg.default_speed_mm_s if speed is None else float(speed)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"speed must be positive, got {speed!r}")
            if v > cfg.max_speed_mm_s:
                self.clips["speed"] += 1
                v = cfg.max_speed_mm_s
            duration = max(
                dist / v,
                abs(self._z - z_now) * 1e3 / v,
                abs(_wrap_angle(target.roll - cur.roll)) / cfg.roll_speed_rad_s,
            )
            # roll goes the short way round; the arm gets the same angle modulo 2 pi
            roll_goal = cur.roll + _wrap_angle(target.roll - cur.roll)
            interp.start(
                np.array([cur.x, cur.y, cur.roll, z_now]),
                np.array([target.x, target.y, roll_goal, self._z]),
                duration,
            )
            self._move_handle = None
        else:
            interp.cancel()
            self._move_handle = psm.move_cp(
                mapping.to_psm(target.x, target.y, target.roll, self._z)
            )
        return target

    def set_height(self, down: bool) -> None:
        """Start a vertical move to the grasp (True) or travel (False) height."""
        psm, mapping, interp = self._ready()
        interp.cancel()
        self._z = self.cfg.z_grasp_m if down else self.cfg.z_travel_m
        self._down = bool(down)
        cur, _ = self._setpoint()
        self._move_handle = psm.move_cp(mapping.to_psm(cur.x, cur.y, cur.roll, self._z))

    def set_jaw(self, open: bool) -> None:
        psm, _, _ = self._ready()
        if open:
            self._jaw_handle = psm.jaw.open(angle=self.cfg.jaw_open_rad)
        else:
            self._jaw_handle = psm.jaw.close()
        self._jaw_is_open = bool(open)

    def hold(self) -> None:
        """Stop where the setpoint is now (interpolation cancelled, move_cp preempted)."""
        if self.psm is None:
            return
        if self._interp is not None:
            self._interp.cancel()
        frame = crtk_value(self.psm.setpoint_cp())
        self.psm.servo_cp(frame)
        self._move_handle = None

    def is_busy(self) -> bool:
        if self.psm is None:
            return False
        if self._interp is not None and self._interp.busy:
            return True
        for handle in (self._move_handle, self._jaw_handle):
            if handle is not None and handle.is_busy():
                return True
        return False

    def commanded_pose(self) -> Pose:
        return self._setpoint()[0]

    def encoder_pose(self) -> Pose:
        self._ready()
        assert self._map is not None
        return self._map.from_psm(crtk_value(self.psm.measured_cp()))[0]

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
        _, _, interp = self._ready()
        return interp.step(now)

    # --- internals -------------------------------------------------------------------------
    def _ready(self) -> tuple[Any, PsmMapping, _ServoInterpolator]:
        if self.psm is None or self._map is None or self._interp is None:
            raise RuntimeError("DvrkRobot is not connected; call connect() first")
        if self._interp.error is not None:
            raise DvrkError(f"servo interpolation failed: {self._interp.error}")
        return self.psm, self._map, self._interp

    def _setpoint(self) -> tuple[Pose, float]:
        if self.psm is None or self._map is None:
            raise RuntimeError("DvrkRobot is not connected; call connect() first")
        return self._map.from_psm(crtk_value(self.psm.setpoint_cp()))

    def _send_servo(self, state: np.ndarray) -> None:
        assert self._map is not None
        self.psm.servo_cp(self._map.to_psm(state[0], state[1], state[2], state[3]))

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
