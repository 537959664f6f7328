"""The arm: the dVRK through crtk, and the fake that stands in for crtk in CI.

- ``dvrk_connection``: the one connection to a PSM (crtk / dvrk / PyKDL imported on connect, or
  injected), ``DvrkConfig`` and the board-mm <-> PSM-metres frame map;
- ``dvrk``: ``DvrkRobot``, the ``Robot`` protocol on that connection, with every limit applied at
  the actuator boundary (workspace, step, hold in ``finally``);
- ``fake_dvrk``: ``FakeDvrk``, the crtk / dvrk / PyKDL API faked at its lowest layer.

Which arm and camera a session uses together is ``deploy.rig.hardware``.

May import: core.
"""
