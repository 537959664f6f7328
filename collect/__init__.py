"""collect: record demonstrations (RGB + tool pose) into the Zarr demo store.

``collect.store`` is the store's only reader/writer (see docs/FORMAT.md); ``collect.protocol``
runs the paper's protocol against a backend (``collect.sim_backend``, ``collect.dvrk_backend``)
with an operator (``collect.operators``); ``collect.record`` holds the entry functions and
``collect.cli`` the ``ivs-collect`` command.
"""
