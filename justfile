# IVS routine tasks. `just --list` shows them all.
set shell := ["bash", "-euo", "pipefail", "-c"]

py := ".venv/bin/python"
store := "data/demos_A"
run := "runs/ivs_A_k4"
model := "data/ivs_A_k4.onnx"

# Create the virtual environment and install everything (CPU torch from the local wheel).
install:
    test -x {{py}} || python3 -m venv .venv
    {{py}} -m pip install -q --upgrade pip
    {{py}} -m pip install -q torch==2.13.0
    {{py}} -m pip install -q -e ".[dev]"

# The main job on the simulator at a small budget (see README).
demo: install
    {{py}} scripts/demo.py

# Run the test suite (the command CI runs).
test:
    {{py}} -m pytest -q

lint:
    .venv/bin/ruff check . && .venv/bin/ruff format --check .

fmt:
    .venv/bin/ruff format . && .venv/bin/ruff check --fix .

# Interactive teleop collection on the simulator (keyboard, in the terminal).
collect instrument="A":
    .venv/bin/ivs-collect teleop --backend sim --out {{store}} --instrument {{instrument}}

# Scripted-supervisor collection of the paper's 360 demonstrations.
collect-sim instrument="A" seed="100":
    .venv/bin/ivs-collect sim --out {{store}} --instrument {{instrument}} --reps 15 --seed {{seed}}

train:
    .venv/bin/ivs-train fit --data {{store}} --out {{run}} --ensemble 4

export:
    .venv/bin/ivs-train export --run {{run}} --out {{model}} --omega 0.9 --kappa 4

# Uncalibrated baseline on one instrument (UNCAL reporting seeds start at 70000).
eval-uncal instrument="A" trials="50" seed="70000":
    .venv/bin/ivs-deploy eval --policy uncal --instrument {{instrument}} --trials {{trials}} --seed {{seed}} --json out/uncal_{{instrument}}.json

eval-ivs instrument="A" trials="30" seed="60000":
    .venv/bin/ivs-deploy eval --policy ivs --model {{model}} --instrument {{instrument}} --trials {{trials}} --seed {{seed}} --json out/ivs_{{instrument}}.json

# Simulator speed: physics steps/s, render time, sim/wall ratio of a full trial.
bench-sim:
    {{py}} scripts/bench_sim.py

# Preprocessing + inference latency for k = 1, 2, 4, 8.
bench-infer:
    {{py}} scripts/bench_infer.py

# Calibration table of the uncalibrated baseline against the paper.
calibrate-report trials="50" seed="70000":
    {{py}} scripts/uncal_report.py --trials {{trials}} --seed {{seed}}

snapshot:
    .venv/bin/ivs-sim snapshot --instrument A --seed 0 --out docs/scene.png

# Regenerate the committed CI regression model from data/demos_A.
regress-model:
    {{py}} scripts/make_regress_model.py --data {{store}}

# The paper's four tables in the simulator, from an empty folder (about 30 min on 2 cores).
reproduce trials="50":
    {{py}} scripts/reproduce.py --out out/reproduce --trials {{trials}}
