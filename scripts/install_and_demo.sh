#!/usr/bin/env bash
# Install IVS into .venv (CPU torch 2.13.0) and run the main job on the simulator.
set -euo pipefail
cd "$(dirname "$0")/.."
test -x .venv/bin/python || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e ".[dev]"
exec .venv/bin/python scripts/demo.py "$@"
