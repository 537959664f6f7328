"""The vocabulary every room of ``deploy`` shares: nothing here moves a robot or reads a camera.

- ``interfaces``: the ``Robot``, ``Camera`` and ``Clock`` protocols, ``Pose`` and ``Frame``;
- ``clock``: the wall clock and the fake clock tests and the simulator pace loops with;
- ``timing``: absolute-deadline pacing and per-section cycle timings (``Rate``, ``CycleTimer``);
- ``kit``: the FLS peg-transfer kit's facts (pegs, blocks, grasp points), in millimetres;
- ``files``: reading a file a user named (regular files only, size-capped, never blocking);
- ``conventions``: the command-line convention the four tools share (exit codes, ``--json``,
  ``-v/-q``, ``--version``, help with defaults), used by ``collect`` and ``train`` too.

May import: nothing else of ``deploy`` (numpy and the standard library only).
"""
