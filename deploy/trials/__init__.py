"""Trials and their evaluation: the paper's trial, many of them, their statistics and pictures.

- ``trial``: the paper's trial (6 transfers out, 6 back) over a coarse policy and a corrector;
- ``vision_trial``: the same trial on the robot, perceived through the camera;
- ``config`` / ``eval``: ``EvalConfig`` and ``evaluate``, trials in parallel on the simulator;
- ``correctors``: what each policy plugs into the trial runner (IVS's servo, CAL's compensator);
- ``stats`` / ``plots``: Wilson intervals, result plots;
- ``replay``: one trial rerun and rendered as a video.

May import: core, robot, vision, policy, rig.
"""
