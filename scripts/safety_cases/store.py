"""Probe cases (scripts/probe_safety.py): the store area."""

from __future__ import annotations

CASES: list = []  # (boundary, name, fn) — fn() returns the result dict probe_safety.py documents
