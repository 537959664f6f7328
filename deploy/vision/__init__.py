"""What the camera sees: frame sources, RGB-D, perception, registration files, the tool tip.

- ``camera``: RGB cameras (OpenCV, ROS image topics, playback) and the world<->pixel affine;
- ``rgbd``: RGB-D readers (ROS, RealSense, Zivid), height images, the board plane;
- ``perception``: pegs and blocks located in an RGB-D frame (the coarse planner's input);
- ``registration_fit`` / ``registration``: the camera<->robot fits and the registration file;
- ``tool_tip``: where the instrument's tip is in a full frame (the servo's re-approach);
- ``overlay``: perception drawn over a frame (``ivs-deploy perceive``);
- ``video``: frames into an mp4 (trial replays, episode views).

The procedure that moves the arm to register the camera is ``deploy.rig.register``.

May import: core.
"""
