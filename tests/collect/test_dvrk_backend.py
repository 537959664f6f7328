"""The dVRK recorder against the fake crtk / dvrk API: it records camera + PSM pose, segments with
keys, and never commands the arm (the surgeon console moves it)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from collect.dvrk_backend import DvrkRecorderConfig
from collect.protocol import ProtocolConfig
from collect.record import TeleopConfig, record_teleop
from collect.store import DemoReader, check_store
from deploy.core.clock import FakeClock
from deploy.core.kit import PEGS_MM as FLS_PEGS_MM
from deploy.robot import fake_dvrk
from deploy.robot.dvrk_connection import DvrkConfig
from deploy.vision.camera import CameraConfig, PlaybackCamera

ORIGIN_M = (0.02, -0.01)
AFFINE = ((7.5, 0.0, 10.0), (0.0, -7.5, 480.0))


class Console:
    """Keys for the recorder, and the surgeon's hand on the fake arm between them."""

    def __init__(self, fake, keys: list, moves: dict[int, tuple[float, float]]) -> None:
        self.fake, self.keys, self.moves, self.calls = fake, list(keys), moves, 0

    def get(self, timeout: float):
        self.calls += 1
        if self.calls in self.moves:  # the console's teleop moves the arm (board mm)
            x, y = self.moves[self.calls]
            psm = self.fake.psm
            f = psm.setpoint_cp()[0]
            psm.teleop_to(
                type(f)(f.M, type(f.p)(ORIGIN_M[0] + 1e-3 * x, ORIGIN_M[1] + 1e-3 * y, f.p[2]))
            )
        if not self.keys:
            raise RuntimeError("out of keys")
        return self.keys.pop(0)


def test_records_pose_and_frames_without_commanding_the_arm(tmp_path: Path) -> None:
    clock = FakeClock(100.0)
    fake = fake_dvrk.FakeDvrk(convention="tuple", time_fn=clock.now, sleep_fn=lambda dt: None)
    frames = np.random.default_rng(0).integers(0, 255, (8, 48, 64, 3), dtype=np.uint8)
    cam = PlaybackCamera(frames, CameraConfig(affine=AFFINE), clock=clock, loop=True)
    cfg = DvrkRecorderConfig(
        instrument="LND-serial-123",
        dvrk=DvrkConfig(node_name="ivs_collect", home_on_connect=False, origin_m=ORIGIN_M),
    )
    # trial 1 (pick peg 3): space starts, ticks pass, enter ends, a accepts;
    # trial 2 (place peg 3): space, r redoes while recording; space again, enter, then q at review.
    keys = (
        ["space"]
        + [None] * 9
        + ["enter", "a"]
        + ["space", None, "r"]
        + ["space", None, "enter", "q"]
    )
    console = Console(fake, keys, moves={3: (30.0, 20.0), 6: (31.0, 20.5)})
    with open(os.devnull, "w") as devnull:
        s = record_teleop(
            TeleopConfig(out=tmp_path / "demos", backend="dvrk", instrument="LND-serial-123",
                         protocol=ProtocolConfig(reps=1, pegs=(3,)), user="surgeon", dvrk=cfg),
            keys=console, out=devnull, modules=fake, camera=cam, clock=clock,
        )  # fmt: skip
    assert s["episodes"] == 1 and s["session"]["quit"] and s["session"]["redone"] == 1
    psm = fake.psm
    assert psm.log == [], f"the recorder commanded the arm: {psm.log}"
    r = DemoReader(tmp_path / "demos")
    ep = r.episode(0)
    assert ep.meta["operator"] == "dvrk-console:surgeon"
    assert ep.meta["instrument"] == "LND-serial-123" and ep.meta["seed"] >= 0
    np.testing.assert_allclose(
        ep.meta["peg_px"], np.array(AFFINE)[:, :2] @ FLS_PEGS_MM[3] + np.array(AFFINE)[:, 2]
    )
    assert set(ep.data) == {"rgb", "encoder_xy", "roll", "jaw_open", "t", "setpoint_xy"}
    xy = ep.data["encoder_xy"]
    np.testing.assert_allclose(xy[-1], (31.0, 20.5), atol=1e-3)  # the last pose the console set
    assert np.allclose(ep.data["setpoint_xy"], xy)
    assert abs(ep.data["roll"]).max() < 1e-6
    np.testing.assert_allclose(np.diff(ep.data["t"]), 0.2, atol=1e-6)
    assert ep.num_frames >= 3
    assert r.attrs["camera"]["world_to_pixel"] == [list(row) for row in AFFINE]
    assert r.attrs["producer"]["backend"] == "dvrk"
    assert check_store(tmp_path / "demos").ok


def test_missing_dvrk_stack_says_what_to_install(tmp_path: Path) -> None:
    from collect.dvrk_backend import DvrkBackend
    from deploy.robot.dvrk_connection import DvrkUnavailableError

    frames = np.zeros((1, 8, 8, 3), np.uint8)
    backend = DvrkBackend(DvrkRecorderConfig(), PlaybackCamera(frames, loop=True))
    try:
        import crtk  # noqa: F401

        pytest.skip("crtk is installed here")
    except ImportError:
        pass
    with pytest.raises(DvrkUnavailableError, match="crtk"):
        backend.connect()
    assert math.isfinite(backend.now())
