"""Evaluation sweeps: grids of eval cells, each trial run once, resumable, local or on Ray.

- ``spec``: the sweep spec (TOML) and its expansion into cells;
- ``chunks``: the unit an engine runs (a few seeds of one cell) and the results;
- ``store``: finished trials on disk, written atomically, locked;
- ``sweep``: ``run_sweep``, planning, the local process pool, resuming;
- ``ray_engine``: the same chunks on a Ray cluster;
- ``tables``: the CSV / Parquet / JSON tables and the plot; ``cli``: ``ivs-deploy sweep``.

docs/SWEEP.md describes the spec and the outputs.

May import: core, robot, vision, policy, rig, trials.
"""
