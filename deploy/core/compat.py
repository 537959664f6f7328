"""What the oldest Python the robot side supports (3.10, ROS 2 Humble's) lacks, in one place.

- ``tomllib`` (3.11): the ``tomli`` package it was taken from, on 3.10 (a dependency there).
- ``UTC`` (``datetime.UTC`` is 3.11): ``datetime.timezone.utc``.
"""

from __future__ import annotations

import datetime as _dt
import sys

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

UTC = _dt.timezone.utc

__all__ = ["UTC", "tomllib"]
