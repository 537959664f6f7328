"""The dVRK backend assembled: which arm and frame map, which camera, which registration.

``HardwareConfig`` names the parts; ``build_hardware(cfg)`` builds (does not connect) the
``deploy.robot.dvrk.DvrkRobot`` and its camera (``deploy.vision.camera.open_camera``, or an RGB-D
``deploy.vision.rgbd.RgbdHeightCamera`` for an RGB-D spec). Every file it names is read as
what it is (``load_dvrk_config``, ``load_camera_config``, ``load_registration``: regular files
only, each field checked, errors naming the file and the field). ``add_hardware_args`` /
``hardware_config_from_args`` are the command-line side, shared by ``ivs-deploy serve`` and
``ivs-deploy register``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path

from deploy.core.interfaces import Camera, Clock
from deploy.robot.dvrk import DvrkRobot
from deploy.robot.dvrk_connection import DvrkConfig, load_dvrk_config
from deploy.vision.camera import CAMERA_SPEC_HELP, CameraConfig, load_camera_config, open_camera
from deploy.vision.registration import load_registration
from deploy.vision.rgbd import RGBD_SPEC_HELP, RgbdHeightCamera, open_rgbd


@dataclass(frozen=True)
class HardwareConfig:
    """The dVRK backend: which arm (and its frame map) and which camera."""

    dvrk_config: Path | None = None  # TOML with DvrkConfig fields; None: the defaults
    arm: str | None = None  # overrides the config's arm (PSM1 by default)
    camera: str = (
        "opencv:0"  # KIND:SOURCE, see deploy.vision.camera.open_camera and deploy.vision.rgbd
    )
    camera_config: Path | None = None  # TOML/JSON with the camera's world->pixel affine
    #: registration TOML (``ivs-deploy register``): its robot_to_px replaces the affine, its
    #: board frame enables trials through perception
    registration: Path | None = None


def build_hardware(cfg: HardwareConfig, clock: Clock | None = None) -> tuple[DvrkRobot, Camera]:
    """Build (not connect) the dVRK robot and its camera (an RGB-D spec gives a
    ``deploy.vision.rgbd.RgbdHeightCamera``; the others an RGB camera)."""
    dcfg = load_dvrk_config(cfg.dvrk_config) if cfg.dvrk_config else DvrkConfig()
    if cfg.arm:
        dcfg = replace(dcfg, arm=cfg.arm)  # checked again: DvrkConfigError names the field
    cam_cfg = load_camera_config(cfg.camera_config) if cfg.camera_config else CameraConfig()
    if cfg.registration is not None:  # a registration file, refused if it is anything else
        cam_cfg = replace(cam_cfg, affine=load_registration(cfg.registration).robot_to_px)
    reader = open_rgbd(cfg.camera)
    if reader is not None:
        return DvrkRobot(dcfg), RgbdHeightCamera(reader, cam_cfg.affine)
    return DvrkRobot(dcfg), open_camera(cfg.camera, cam_cfg, clock)


def add_hardware_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options for ``--backend dvrk``: the arm and its camera (for ``ivs-deploy serve``)."""
    g = parser.add_argument_group("dVRK backend")
    g.add_argument(
        "--dvrk-config", default=None, help="TOML with DvrkConfig fields (frame map; default: none)"
    )
    g.add_argument("--arm", default=None, help="dVRK arm name, overrides the config (PSM1)")
    g.add_argument(
        "--camera",
        default="opencv:0",
        help=f"{CAMERA_SPEC_HELP}; {RGBD_SPEC_HELP} (default: %(default)s)",
    )
    g.add_argument(
        "--camera-config",
        default=None,
        help="TOML/JSON with the world->pixel affine, or a registration TOML (default: none)",
    )
    g.add_argument(
        "--registration",
        default=None,
        help="registration TOML from `ivs-deploy register`: the camera map and the board frame "
        "(default: none)",
    )
    return parser


def hardware_config_from_args(args: argparse.Namespace) -> HardwareConfig:
    """The ``HardwareConfig`` for ``add_hardware_args`` options (the CLI side of the line)."""
    return HardwareConfig(
        dvrk_config=Path(args.dvrk_config) if args.dvrk_config else None,
        arm=args.arm,
        camera=args.camera,
        camera_config=Path(args.camera_config) if args.camera_config else None,
        registration=Path(args.registration) if getattr(args, "registration", None) else None,
    )
