"""Robots and cameras assembled into something a session can drive, real or simulated.

- ``hardware``: ``HardwareConfig`` and ``build_hardware``: a ``DvrkRobot`` and its camera (and
  registration) from config files, and the ``--backend dvrk`` flags;
- ``sim``: ``SimSession``, a ``sim2d`` world as robot, camera and referee (``sim2d`` imported
  only when chosen);
- ``sim_dvrk``: the whole dVRK path without hardware: ``FakeDvrk`` wired to a ``sim2d`` world;
- ``register``: camera<->robot registration, the tool visiting a grid under the camera.

May import: core, robot, vision.
"""
