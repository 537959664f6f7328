"""deploy: run an exported IVS ensemble on a robot (dVRK or the sim2d simulator).

Nothing in this package imports torch or ``train``; the robot PC installs it with ``pip install '.[deploy]'`` from a checkout.
"""
