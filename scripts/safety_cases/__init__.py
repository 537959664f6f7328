"""The probe cases of scripts/probe_safety.py, one module per area (robot, servo, daemon, store).

Each module defines ``CASES``: a list of ``(boundary, name, fn)``; ``fn()`` runs one misuse and
returns the result dict that scripts/probe_safety.py documents.
"""

from __future__ import annotations

import logging
from collections.abc import Callable


def quiet(fn: Callable[[], dict]) -> Callable[[], dict]:
    """``fn`` with logging off while it runs (each case runs in a process of its own, and the
    faults and refusals it provokes are logged as errors on purpose)."""

    def case() -> dict:
        logging.disable(logging.CRITICAL)
        try:
            return fn()
        finally:
            logging.disable(logging.NOTSET)

    case.__name__ = getattr(fn, "__name__", "case")
    return case
