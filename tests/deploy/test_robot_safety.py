"""The robot side fails safe: dVRK configs are range-checked, the adapter refuses to send a
non-finite or out-of-workspace frame on every path to the arm, and ``hold()`` never echoes a bad
setpoint readback (docs/DEPLOY.md, section 3)."""

from __future__ import annotations

import math
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from refusals import refused_at_once, refuses_field
from test_dvrk import SeqCamera, StepClock

import deploy.robot.fake_dvrk as kdl
from deploy.core.clock import FakeClock
from deploy.core.interfaces import Pose
from deploy.robot.dvrk import DvrkRobot
from deploy.robot.dvrk_connection import (
    DvrkConfig,
    DvrkError,
    PsmMapping,
    load_dvrk_config,
)
from deploy.robot.fake_dvrk import FakeDvrk, Frame, Rotation, Vector

CFG = DvrkConfig(origin_m=(-0.05, 0.02), z_travel_m=-0.10, z_grasp_m=-0.115)
MARGIN_M = 1e-3  # the workspace box's margin beyond the limits and heights (docs/DEPLOY.md)


def frame_at(cfg: DvrkConfig, x: float, y: float, roll: float = 0.0, z: float | None = None):
    return PsmMapping(cfg, kdl).to_psm(x, y, roll, cfg.z_travel_m if z is None else z)


def make(cfg: DvrkConfig = CFG, initial: Frame | None = None, connect: bool = True):
    clock = FakeClock(10.0)
    fake = FakeDvrk(
        "tuple",
        initial_frame=initial if initial is not None else frame_at(cfg, 50.0, 30.0),
        time_fn=clock.now,
        sleep_fn=clock.advance,
    )
    robot = DvrkRobot(cfg, modules=fake, threaded=False, time_fn=clock.now)
    if connect:
        robot.connect()
    return clock, fake, robot


def frame_values(f) -> np.ndarray:
    return np.array([f.p[0], f.p[1], f.p[2], *(f.M[i, j] for i in range(3) for j in range(3))])


def inside(cfg: DvrkConfig, f) -> bool:
    """Whether a PSM frame is finite and inside the config's workspace box (plus the margin)."""
    v = frame_values(f)
    if not np.isfinite(v).all():
        return False
    pose, z = PsmMapping(cfg, kdl).from_psm(f)
    m = 1e3 * MARGIN_M
    lo_z, hi_z = sorted((cfg.z_grasp_m, cfg.z_travel_m))
    return (
        cfg.x_limits_mm[0] - m <= pose.x <= cfg.x_limits_mm[1] + m
        and cfg.y_limits_mm[0] - m <= pose.y <= cfg.y_limits_mm[1] + m
        and lo_z - MARGIN_M <= z <= hi_z + MARGIN_M
    )


def sent_frames(fake: FakeDvrk) -> list:
    return [e[2] for e in fake.psm.log if e[0] in ("move_cp", "servo_cp")]


def assert_all_sent_inside(fake: FakeDvrk, cfg: DvrkConfig = CFG) -> None:
    bad = [f for f in sent_frames(fake) if not inside(cfg, f)]
    assert not bad, f"frames outside the workspace reached the arm: {bad}"


def nan_frame() -> Frame:
    return Frame(Rotation.RPY(math.pi, 0.0, 0.0), Vector(float("nan"), 0.02, -0.1))


# --- finding 1: dVRK config files are range-checked --------------------------------------------

BAD_FIELDS = [
    ("origin_m", "[nan, 0.0]"),
    ("origin_m", "[inf, 0.0]"),
    ("origin_m", "[-inf, 0.0]"),
    ("origin_m", '["0.1", 0.0]'),
    ("origin_m", "[5.0, 0.0]"),
    ("origin_m", "[0.0]"),
    ("origin_m", "[true, 0.0]"),
    ("z_travel_m", "nan"),
    ("z_travel_m", "2.0"),
    ("z_travel_m", '"high"'),
    ("z_travel_m", "true"),
    ("z_grasp_m", "-inf"),
    ("z_grasp_m", "-0.1"),  # equal to z_travel_m: no stroke between the two heights
    ("z_grasp_m", "-0.9"),  # 800 mm below the travel height
    ("tool_rpy0", "[nan, 0.0, 0.0]"),
    ("tool_rpy0", "[3.14, 0.0]"),
    ("tool_rpy0", "[100.0, 0.0, 0.0]"),
    ("tool_rpy0", '"pi, 0, 0"'),
    ("jaw_open_rad", "nan"),
    ("jaw_open_rad", "3.0"),
    ("jaw_open_rad", "-0.5"),
    ("jaw_open_rad", "true"),
    ("roll_offset_rad", "inf"),
    ("roll_offset_rad", '"0"'),
    ("roll_offset_rad", "1e300"),
    ("max_move_mm", "1e9"),
    ("servo_hz", "true"),
    ("servo_hz", "1e6"),
    ("home_on_connect", "1"),
    ("arm", "3"),
    ("arm", '""'),
    ("x_limits_mm", "[-10.0, 1e6]"),
    ("y_limits_mm", "[nan, 73.0]"),
    ("roll_limits_rad", "[-100.0, 100.0]"),
    ("axes", "[[nan, 0.0], [0.0, 1.0]]"),
    ("axes", '[["1", 0.0], [0.0, 1.0]]'),
    ("default_speed_mm_s", "1e9"),
    ("timeout_s", "-1.0"),
]


@pytest.mark.parametrize(("field", "value"), BAD_FIELDS)
def test_dvrk_config_file_refuses_bad_values(tmp_path: Path, field: str, value: str) -> None:
    refuses_field(load_dvrk_config, tmp_path / "psm.toml", field, value)


def test_dvrk_config_in_code_refuses_bad_values() -> None:
    for kw in (
        {"z_travel_m": float("nan")},
        {"origin_m": (0.0, 2.0)},
        {"tool_rpy0": (math.pi, 0.0, float("inf"))},
        {"jaw_open_rad": float("nan")},
        {"home_on_connect": "no"},
        {"roll_offset_rad": True},
    ):
        with pytest.raises(ValueError, match=f"DvrkConfig.{next(iter(kw))}"):
            DvrkConfig(**kw)


def test_dvrk_config_accepts_the_documented_example(tmp_path: Path) -> None:
    p = tmp_path / "psm1.toml"
    p.write_text(
        'arm = "PSM1"\norigin_m = [-0.052, 0.021]\naxes = [[1.0, 0.0], [0.0, -1.0]]\n'
        "tool_rpy0 = [3.14159, 0.0, 0.0]\nz_travel_m = -0.100\nz_grasp_m = -0.115\n"
        "x_limits_mm = [-10.0, 111.4]\ny_limits_mm = [-10.0, 73.0]\nsmall_move_mm = 3.0\n"
        "servo_hz = 200.0\njaw_open_rad = 1\n"
    )
    cfg = load_dvrk_config(p)
    assert cfg.origin_m == (-0.052, 0.021) and cfg.jaw_open_rad == 1.0
    assert isinstance(cfg.jaw_open_rad, float) and cfg.axes == ((1.0, 0.0), (0.0, -1.0))
    # numpy numbers and lists from code are accepted and stored as float tuples
    c2 = DvrkConfig(origin_m=np.array([0.01, 0.02]), z_grasp_m=np.float64(-0.11))
    assert c2.origin_m == (0.01, 0.02) and type(c2.origin_m[0]) is float


# --- boundary 10: the dVRK config is a regular file, read at once ------------------------------


@pytest.mark.parametrize("kind", ["fifo", "dir", "devzero"])
def test_dvrk_config_refuses_fifo_dir_and_devices(tmp_path: Path, kind: str) -> None:
    from deploy.rig.hardware import HardwareConfig, build_hardware

    if kind == "fifo":
        path = tmp_path / "psm.toml"
        os.mkfifo(path)
    elif kind == "dir":
        path = tmp_path / "psm.toml"
        path.mkdir()
    else:
        path = Path("/dev/zero")
    msg = str(refused_at_once(load_dvrk_config, path))
    assert str(path) in msg and "\n" not in msg
    hardware = lambda p: build_hardware(HardwareConfig(dvrk_config=p, camera="fake"))  # noqa: E731
    msg = str(refused_at_once(hardware, path))
    assert str(path) in msg


# --- finding 1: the adapter's last line of defence ---------------------------------------------


def test_workspace_box_in_psm_metres() -> None:
    from deploy.robot.dvrk_connection import PsmWorkspace

    box = PsmWorkspace(CFG)
    lo, hi = box.lo_m, box.hi_m
    np.testing.assert_allclose(lo, [-0.05 - 0.011, 0.02 - 0.011, -0.116], atol=1e-12)
    np.testing.assert_allclose(hi, [-0.05 + 0.1124, 0.02 + 0.074, -0.099], atol=1e-12)
    mirrored = DvrkConfig(origin_m=(0.1, 0.0), axes=((0.0, 1.0), (1.0, 0.0)))  # x <-> y
    box = PsmWorkspace(mirrored)
    np.testing.assert_allclose(box.lo_m[:2], [0.1 - 0.011, -0.011], atol=1e-12)
    np.testing.assert_allclose(box.hi_m[:2], [0.1 + 0.074, 0.1124], atol=1e-12)
    assert box.problem(frame_at(mirrored, 50.0, 30.0)) is None
    assert "board y" in box.problem(frame_at(mirrored, 50.0, 80.0))
    assert "z" in box.problem(frame_at(mirrored, 50.0, 30.0, z=-0.2))
    assert "non-finite" in box.problem(nan_frame())


@pytest.mark.parametrize(
    "pose",
    [
        Pose(float("nan"), 30.0, 0.0),
        Pose(50.0, float("inf"), 0.0),
        Pose(50.0, 30.0, float("-inf")),
        Pose("51", 30.0, 0.0),  # type: ignore[arg-type]
        Pose(None, 30.0, 0.0),  # type: ignore[arg-type]
    ],
)
def test_move_to_refuses_a_bad_target_and_holds(pose: Pose) -> None:
    clock, fake, robot = make()
    robot.move_to(Pose(51.0, 30.0, 0.0))
    robot.servo_step(clock.now())
    clock.advance(0.05)
    robot.servo_step(clock.now())  # half-way along the interpolation
    n = len(fake.psm.log)
    good = sent_frames(fake)[-1]
    with pytest.raises(DvrkError, match="target") as e:
        robot.move_to(pose)
    assert isinstance(e.value, ValueError) and "\n" not in str(e.value)
    new = fake.psm.log[n:]
    assert [c[0] for c in new] == ["servo_cp"] and new[0][2] == good  # held where it was
    assert not robot.is_busy() and not robot.servo_step(clock.now() + 1.0)
    assert_all_sent_inside(fake)


def test_set_height_refuses_a_height_outside_the_workspace() -> None:
    _, fake, robot = make(replace(CFG))  # a copy: this test corrupts it
    object.__setattr__(robot.cfg, "z_grasp_m", 2.0)  # a config corrupted after it was checked
    with pytest.raises(DvrkError, match="z"):
        robot.set_height(True)
    object.__setattr__(robot.cfg, "z_grasp_m", float("nan"))
    with pytest.raises(DvrkError, match="non-finite"):
        robot.set_height(True)
    assert fake.psm.commands("move_cp") == [] and not robot.is_down()
    assert_all_sent_inside(fake)


def test_no_move_from_outside_the_workspace_until_brought_back_in() -> None:
    _, fake, robot = make(initial=frame_at(CFG, 50.0, 30.0, z=0.2))  # the arm starts 300 mm up
    for move in (
        lambda: robot.move_to(Pose(80.0, 40.0, 0.0)),
        lambda: robot.move_to(Pose(50.5, 30.0, 0.0)),
        lambda: robot.set_height(False),  # every line starts outside: brought in by hand only
    ):
        with pytest.raises(DvrkError, match="outside the workspace"):
            move()
    robot.hold()  # holding where it is moves nothing and is allowed
    assert fake.psm.commands("move_cp") == []
    start = frame_at(CFG, 50.0, 30.0, z=0.2)
    assert all(c[2] == start for c in fake.psm.commands("servo_cp"))  # only ever held in place


@pytest.mark.parametrize("goal", [[float("nan"), 30.0, 0.0, -0.1], [500.0, 30.0, 0.0, -0.1]])
def test_the_interpolator_refuses_bad_frames(goal: list) -> None:
    clock, fake, robot = make()
    robot._interp.start(np.array([50.0, 30.0, 0.0, -0.1]), np.array(goal), 0.05)
    with pytest.raises(DvrkError, match="servo_cp"):
        for _ in range(20):
            robot.servo_step(clock.now())
            clock.advance(0.005)
    assert_all_sent_inside(fake)
    assert not robot.is_busy()
    with pytest.raises(DvrkError):  # the adapter stays faulted until reconnected
        robot.move_to(Pose(50.5, 30.0, 0.0))
    assert_all_sent_inside(fake)


def test_the_interpolator_thread_refuses_bad_frames() -> None:
    fake = FakeDvrk("bare", initial_frame=frame_at(CFG, 50.0, 30.0))
    robot = DvrkRobot(CFG, modules=fake)
    robot.connect()
    try:
        robot._interp.start(
            np.array([50.0, 30.0, 0.0, -0.1]), np.array([50.0, 30.0, 0.0, float("nan")]), 0.05
        )
        deadline = time.monotonic() + 2.0
        while robot._interp.error is None and time.monotonic() < deadline:
            time.sleep(0.005)
        assert isinstance(robot._interp.error, DvrkError)
        assert_all_sent_inside(fake)
        with pytest.raises(DvrkError, match="servo"):
            robot.move_to(Pose(50.5, 30.0, 0.0))
    finally:
        robot.disconnect()
    assert_all_sent_inside(fake)


@pytest.mark.parametrize("angle", [float("nan"), float("inf"), 7.0, "wide"])
def test_jaw_refuses_a_bad_angle(angle) -> None:
    _, fake, robot = make(replace(CFG))  # a copy: this test corrupts it
    object.__setattr__(robot.cfg, "jaw_open_rad", angle)
    with pytest.raises(DvrkError, match="jaw"):
        robot.set_jaw(True)
    assert fake.psm.commands("jaw.open") == [] and not robot.jaw_open()
    robot.set_jaw(False)  # closing takes no angle and stays allowed
    assert fake.psm.commands("jaw.close")


def test_every_frame_sent_on_hostile_targets_is_inside_the_box() -> None:
    rng = np.random.default_rng(0)
    clock, fake, robot = make(DvrkConfig(origin_m=CFG.origin_m, max_move_mm=40.0))
    values = [float("nan"), float("inf"), -1e300, 1e300, -500.0, 500.0, 0.0, 50.0]
    for i in range(60):
        x, y, roll = (
            v if rng.random() < 0.3 else float(rng.uniform(-50, 150)) for v in rng.choice(values, 3)
        )
        try:
            if i % 7 == 3:
                robot.set_height(bool(rng.integers(2)))
            robot.move_to(Pose(x, y, roll), speed=float(rng.uniform(1, 100)))
        except (DvrkError, ValueError):  # DvrkError is the refusal; both are allowed here
            pass
        for _ in range(int(rng.integers(0, 30))):
            robot.servo_step(clock.now())
            clock.advance(0.005)
    assert len(sent_frames(fake)) > 50
    assert_all_sent_inside(fake, robot.cfg)


# --- finding 3: hold() never echoes a bad setpoint readback -------------------------------------


def _after_a_small_move(cfg: DvrkConfig = CFG):
    clock, fake, robot = make(cfg)
    robot.move_to(Pose(51.0, 30.0, 0.0), speed=10.0)
    while robot.servo_step(clock.now()):
        clock.advance(1 / cfg.servo_hz)
    return clock, fake, robot, sent_frames(fake)[-1]


@pytest.mark.parametrize(
    ("cfg", "glitch"),
    [
        (CFG, nan_frame()),
        (CFG, Frame(Rotation.RPY(math.pi, 0.0, 0.0), Vector(-0.05, 0.02, float("inf")))),
        (CFG, Frame(Rotation([[float("nan")] * 3] * 3), Vector(0.001, 0.05, -0.1))),
        (CFG, frame_at(CFG, 51.0 + 200.0, 30.0)),  # jumped 200 mm (max_move_mm 150)
        (DvrkConfig(origin_m=CFG.origin_m, max_move_mm=20.0), frame_at(CFG, 51.0, 80.0)),
    ],
    ids=["nan-x", "inf-z", "nan-rotation", "jump-200mm", "jump-50mm-max-20"],
)
def test_hold_sends_the_last_known_good_frame(cfg: DvrkConfig, glitch: Frame) -> None:
    clock, fake, robot, good = _after_a_small_move(cfg)
    fake.psm.setpoint_glitch = glitch
    with pytest.raises(DvrkError, match="setpoint_cp") as e:
        robot.commanded_pose()
    assert "\n" not in str(e.value)
    n = len(fake.psm.log)
    robot.hold()
    held = [c[2] for c in fake.psm.log[n:] if c[0] == "servo_cp"]
    assert held and all(f == good for f in held), f"hold sent {held}, not {good}"
    with pytest.raises(DvrkError):  # every command refuses while the readback is bad
        robot.move_to(Pose(51.5, 30.0, 0.0))
    assert_all_sent_inside(fake, cfg)
    robot.disconnect()  # the final hold
    assert sent_frames(fake)[-1] == good
    assert_all_sent_inside(fake, cfg)


def test_a_bad_readback_at_connect_refuses_to_connect() -> None:
    _, fake, robot = make(initial=nan_frame(), connect=False)
    with pytest.raises(DvrkError, match="setpoint_cp"):
        robot.connect()
    assert sent_frames(fake) == []


def test_readbacks_along_long_moves_are_not_faults() -> None:
    cfg = DvrkConfig(origin_m=CFG.origin_m, max_move_mm=20.0)
    clock, fake, robot = make(cfg)

    def step(n: int) -> None:  # the interpolator at its rate, the readback checked meanwhile
        for i in range(n):
            robot.servo_step(clock.now())
            clock.advance(1 / cfg.servo_hz)
            if i % 10 == 0:
                robot.commanded_pose()

    robot.move_to(Pose(70.0, 30.0, 0.0))  # a 20 mm line
    step(50)
    robot.set_height(True)  # 15 mm down from wherever it is now
    step(400)
    robot.move_to(Pose(60.0, 45.0, 1.0))  # diagonal, at the grasp height
    step(600)
    robot.hold()
    end = robot.commanded_pose()
    assert (end.x, end.y) == (pytest.approx(60.0), pytest.approx(45.0)) and robot.is_down()
    assert robot.refusals["readback"] == 0
    assert_all_sent_inside(fake, cfg)


def test_a_bad_readback_during_a_correction_holds_at_the_last_good_frame() -> None:
    from deploy.policy.onnx_policy import vote
    from deploy.policy.servo import ServoConfig, run_correction

    clock = StepClock(5.0)
    fake = FakeDvrk(
        "tuple", initial_frame=frame_at(CFG, 50.0, 30.0), time_fn=clock.now, sleep_fn=clock.advance
    )
    robot = DvrkRobot(CFG, modules=fake, threaded=False, time_fn=clock.now)
    clock.robot = robot
    robot.connect()

    class Pol:
        queries = 0

        def query(self, crop, subtask):
            Pol.queries += 1
            if Pol.queries == 4:  # the readback goes bad in the middle of the correction
                fake.psm.setpoint_glitch = nan_frame()
            return vote(np.tile([1.0, 0.0], (4, 1)), np.full(4, 0.1), 0.7, 3)

    try:
        res = run_correction(
            robot, SeqCamera(clock), Pol(), lambda rgb, c: rgb, (0, 0), "pick", clock=clock,
            cfg=ServoConfig(step_mm=0.5),
        )  # fmt: skip
        assert res.outcome == "fault"
    except (DvrkError, ValueError):
        pass  # the servo lets the robot's exception through, after its hold
    servo = fake.psm.commands("servo_cp")
    assert servo and Pol.queries >= 4
    assert_all_sent_inside(fake)
    assert np.isfinite(frame_values(servo[-1][2])).all()


def test_the_documented_config_table_agrees_with_the_checks() -> None:
    """docs/DEPLOY.md's dVRK config table names every field with the range that is checked."""
    import re
    from dataclasses import fields

    from deploy.robot.dvrk_connection import _SPEC

    doc = (Path(__file__).resolve().parents[2] / "docs" / "DEPLOY.md").read_text()
    rows = [ln for ln in doc.splitlines() if ln.startswith("| `") and "|" in ln[3:]]
    subs = (("−", "-"), ("2π", "6.283185"), ("π/2", "1.570796"), ("π", "3.141593"))
    for f in fields(DvrkConfig):
        row = next((r for r in rows if f"`{f.name}`" in r.split("|")[1]), None)
        assert row is not None, f"docs/DEPLOY.md has no row for {f.name}"
        kind, lo, hi, _ = _SPEC[f.name]
        if kind in ("name", "bool", "axes"):
            continue
        text = row.split("|")[3]
        for a, b in subs:
            text = text.replace(a, b)
        numbers = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", text)]
        for bound in (lo, hi):
            assert any(math.isclose(bound, n, rel_tol=1e-5) for n in numbers), (f.name, row)
