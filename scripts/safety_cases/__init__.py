"""The probe cases of scripts/probe_safety.py, one module per area (robot, servo, daemon, store).

Each module defines ``CASES``: a list of ``(boundary, name, fn)``; ``fn()`` runs one misuse and
returns the result dict that scripts/probe_safety.py documents.
"""
