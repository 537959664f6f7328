# IVS routine tasks. `just --list` shows them all. Every recipe passes extra flags on to its
# tool (`just train --epochs 3`, `just eval-ivs B --trials 5`: a recipe's named parameters, such as
# eval-ivs's instrument, come first); the tools' convention: docs/CLI.md.
set shell := ["bash", "-euo", "pipefail", "-c"]

py := ".venv/bin/python"
bin := ".venv/bin"
# The validated pipeline: demos (seed 100, starting within 12 mm of the goal, a quarter of the picks
# across the block) -> k = 4 fit (seed 4) ->
# export (its defaults: the paper's omega 0.7, kappa 3). `just reproduce` trains its k = 4 model the same way
# but on demos with the paper's 5 mm start radius (docs/WORLD.md says why the two differ).
store := "data/demos_A"
run := "runs/ivs_A_k4"
model := "data/ivs_A_k4.onnx"
# The robot side's tests (no torch on the robot PC), the demo store among them (the recorder writes
# it there): `just robot-check` runs them with numpy 1.26.
robot_tests := "tests/deploy/test_dvrk.py tests/deploy/test_dvrk_first_contact.py tests/deploy/test_robot_safety.py tests/deploy/test_robot_side_files.py tests/deploy/test_camera.py tests/deploy/test_rgbd.py tests/deploy/test_stamps.py tests/deploy/test_no_torch.py tests/deploy/test_files.py tests/deploy/test_registration.py tests/deploy/test_sim_dvrk.py tests/collect/test_dvrk_backend.py tests/collect/test_store.py tests/collect/test_store_corruption.py"

# Create the virtual environment and install everything (CPU torch from the local wheel).
install:
    test -x {{py}} || python3 -m venv .venv
    {{py}} -m pip install -q --upgrade pip
    {{py}} -m pip install -q torch==2.13.0
    {{py}} -m pip install -q -e ".[dev]"

# The main job on the simulator at a small budget (see README).
demo *args: install
    {{py}} scripts/demo.py {{args}}

# Run the test suite (the command CI runs).
test *args:
    {{py}} -m pytest -q {{args}}

lint:
    {{bin}}/ruff check . && {{bin}}/ruff format --check .

# The robot PC's constraints (docs/ROBOT_PC.md): robot-side code that runs on Python 3.10
# (static check) and robot-side tests in a second venv with numpy 1.26, as on ROS 2 Jazzy.
robot-check *args:
    {{bin}}/vermin -q -t=3.10- --no-tips --violations --eval-annotations deploy collect sim2d
    test -x .venv-robot/bin/python || python3 -m venv .venv-robot
    .venv-robot/bin/python -m pip install -q "numpy==1.26.4" "onnxruntime>=1.17" "opencv-python-headless>=4.8,<4.12" "pymunk>=7,<8" "zarr>=3.1.3,<4" "numcodecs>=0.16.6" "tqdm>=4.60" "pytest>=8" "pytest-timeout>=2" "hypothesis>=6"
    .venv-robot/bin/python -m pip install -q --no-deps -e .
    .venv-robot/bin/python -c "import numpy; assert numpy.__version__ == '1.26.4', numpy.__version__"
    .venv-robot/bin/python -m pytest -q -p no:cacheprovider {{robot_tests}} {{args}}

fmt:
    {{bin}}/ruff format . && {{bin}}/ruff check --fix .

# Interactive teleop collection on the simulator (keyboard, in the terminal).
collect *args:
    {{bin}}/ivs-collect teleop --backend sim --out {{store}} --instrument A {{args}}

# Scripted-supervisor collection of the paper's 360 demonstrations on instrument A.
collect-sim *args:
    {{bin}}/ivs-collect sim --out {{store}} --instrument A --reps 15 --seed 100 {{args}}

# Look at one recorded episode: a contact sheet with the tool path and the target.
view episode="0" *args:
    @case "{{episode}}" in -*) echo "just view: give the episode before the flags (just view 0 {{episode}} ...)" >&2; exit 2;; esac
    {{bin}}/ivs-collect view {{store}} --episode {{episode}} --out out/episode_{{episode}}.png {{args}}

# Fit the k = 4 ensemble on the demo store (reads what collect-sim writes).
train *args:
    {{bin}}/ivs-train fit --data {{store}} --out {{run}} --ensemble 4 --seed 4 {{args}}

# Export the trained run to the model eval-ivs and serve read.
export *args:
    {{bin}}/ivs-train export --run {{run}} --out {{model}} {{args}}

# Uncalibrated baseline on one instrument (UNCAL reporting seeds start at 70000).
eval-uncal instrument="A" *args:
    @case "{{instrument}}" in -*) echo "just eval-uncal: give the instrument before the flags (just eval-uncal A {{instrument}} ...)" >&2; exit 2;; esac
    {{bin}}/ivs-deploy eval --policy uncal --instrument {{instrument}} --trials 50 --seed 70000 --json out/uncal_{{instrument}}.json --plot out/uncal_{{instrument}}.png {{args}}

# IVS on one instrument with the exported model (reporting seeds 60000+).
eval-ivs instrument="A" *args:
    @case "{{instrument}}" in -*) echo "just eval-ivs: give the instrument before the flags (just eval-ivs A {{instrument}} ...)" >&2; exit 2;; esac
    @test -f {{model}} || { echo "no {{model}} yet: run 'just collect-sim && just train && just export' first (about 12 min), or copy out/demo/ivs_A.onnx (what the README's first command writes) there" >&2; exit 1; }
    {{bin}}/ivs-deploy eval --policy ivs --model {{model}} --instrument {{instrument}} --trials 30 --seed 60000 --json out/ivs_{{instrument}}.json --plot out/ivs_{{instrument}}.png {{args}}

# Where the model votes "done" on a pick, over tool positions about the grasp point (PNG + JSON).
termination-map *args:
    @test -f {{model}} || { echo "no {{model}} yet: run 'just collect-sim && just train && just export' first" >&2; exit 1; }
    {{py}} scripts/termination_map.py --model {{model}} {{args}}

# Re-run one IVS trial and render it (seed as in eval's per-trial rows).
replay seed="60000" *args:
    @case "{{seed}}" in -*) echo "just replay: give the seed before the flags (just replay 60000 {{seed}} ...)" >&2; exit 2;; esac
    @test -f {{model}} || { echo "no {{model}} yet: run 'just collect-sim && just train && just export' first" >&2; exit 1; }
    {{bin}}/ivs-deploy replay --policy ivs --model {{model}} --instrument A --seed {{seed}} --out out/trial_{{seed}}.mp4 {{args}}

# Simulator speed: physics steps/s, render time, sim/wall ratio of a full trial.
bench-sim *args:
    {{py}} scripts/bench_sim.py {{args}}

# RGB-D localisation against the judge on random scenes and camera mounts (seeds 60000+).
bench-perception *args:
    {{py}} scripts/bench_perception.py {{args}}

# Camera<->robot registration on the simulator against the truth (seeds 60000+).
bench-registration *args:
    {{py}} scripts/bench_registration.py {{args}}

# Register the camera to the robot (ball on the shaft over a grid); writes out/registration.toml.
register *args:
    {{bin}}/ivs-deploy register --out out/registration.toml {{args}}

# Training-step speed: the current step against the reference, crops/s, GFLOP/s, GEMM peak.
bench-train *args:
    {{py}} scripts/bench_train.py {{args}}

# Preprocessing + inference latency for k = 1, 2, 4, 8.
bench-infer *args:
    {{py}} scripts/bench_infer.py {{args}}

# Calibration table of the uncalibrated baseline against the paper (seeds 70000+).
calibrate-report *args:
    {{py}} scripts/uncal_report.py --trials 50 --seed 70000 {{args}}

# The safety signal: precision / recall of the uncertain flag at predicting a failed correction
# ("report" mode) and the transfers "hold" mode costs, on A, B, C and drawn instruments. It picks
# the on_uncertain default, so it runs on development seeds (1000-49999), not reporting seeds.
uncertainty-report *args:
    {{py}} scripts/uncertainty_report.py {{model}} --instruments A B C lnd_1to2x --draws 8 --trials 20 --seed 20000 --json out/uncertainty_report.json {{args}}

snapshot:
    {{bin}}/ivs-sim snapshot --instrument A --seed 0 --out docs/scene.png

# Regenerate the committed CI regression model from the demo store.
regress-model *args:
    {{py}} scripts/make_regress_model.py --data {{store}} {{args}}

# A grid of eval cells from a TOML spec, resumable (docs/SWEEP.md); `--engine ray` for Ray.
sweep spec="sweeps/example.toml" out="out/sweep_example" *args:
    @case "{{spec}}" in -*) echo "just sweep: give the spec before the flags (just sweep sweeps/example.toml {{spec}} ...)" >&2; exit 2;; esac
    {{bin}}/ivs-deploy sweep {{spec}} --out {{out}} {{args}}

# Wall time of reproduce's 19 cells per sweep engine (local 2 workers, ray 2, local 1).
bench-sweep *args:
    @test -d out/reproduce || { echo "bench-sweep times the models of 'just reproduce' (out/reproduce): run it first" >&2; exit 1; }
    {{py}} scripts/bench_sweep.py --models out/reproduce {{args}}

# The paper's four tables in the simulator, from an empty folder (38.8 min measured on 2 cores).
reproduce *args:
    {{py}} scripts/reproduce.py --out out/reproduce --trials 50 {{args}}
