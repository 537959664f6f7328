"""sim2d: a 2-D pymunk simulator of a cable-driven instrument over the FLS peg-transfer board.

A robot and a camera, nothing more clever. It imports none of the other IVS packages.
"""

from .camera_profile import (
    CameraProfile,
    CameraProfileError,
    load_camera_profile,
    sample_camera_profile,
    shipped_camera_profiles,
)
from .geometry import PEGS_MM
from .profile import InstrumentProfile, ProfileError, load_profile, shipped_profiles
from .render import CameraModel, Look
from .world import (
    BlockObs,
    BlockState,
    Frame,
    Judge,
    PegWorld,
    Perception,
    Pose,
    SimCamera,
    SimClock,
    SimConfig,
    SimRobot,
    Stage,
)

__all__ = [
    "PEGS_MM",
    "BlockObs",
    "CameraProfile",
    "CameraProfileError",
    "BlockState",
    "CameraModel",
    "Frame",
    "InstrumentProfile",
    "Judge",
    "Look",
    "PegWorld",
    "Perception",
    "Pose",
    "ProfileError",
    "SimCamera",
    "SimClock",
    "SimConfig",
    "SimRobot",
    "Stage",
    "load_camera_profile",
    "load_profile",
    "sample_camera_profile",
    "shipped_camera_profiles",
    "shipped_profiles",
]
