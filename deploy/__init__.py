"""deploy: run an exported IVS ensemble on a robot (dVRK or the sim2d simulator).

Nothing in this package imports torch, onnx or ``train``; the robot PC installs it with
``pip install '.[deploy]'`` from a checkout.

One sub-package per concept, layered one way: a room imports only rooms on lower layers, never
a peer or a room above it, not even inside a function (docs/CONTRACTS.md, "Layers";
tests/test_layering.py holds it)::

    5  cli                  ivs-deploy: the command line over everything below
    4  sweeps   daemon      grids of eval cells | the robot PC's HTTP daemon and its session
    3  trials               the paper's trial, eval, statistics, plots, replays
    2  policy   rig         ensemble, servo, coarse planner, CAL | hardware and simulator assembled
    1  robot    vision      the dVRK and its fake | cameras, RGB-D, perception, registration files
    0  core                 protocols, clocks, timing, the kit's facts, the CLI convention

``collect`` and ``train`` take from core, robot, vision and policy only, never from rig,
trials, sweeps, the daemon or the CLI. A newcomer reads ``core/interfaces.py`` first, then
``policy/servo.py`` (the correction loop) and ``trials/trial.py`` (what a trial is).
"""
