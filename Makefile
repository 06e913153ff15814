# User entry points. Every target bootstraps .venv on a fresh machine (python3 -m venv + pip).
PY     ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml constraints.txt | cksum | cut -d' ' -f1)
ARGS   ?=

.PHONY: setup test test-fast lint bench-sim experts train eval bench-train bench-render bench-scaling bench-gym sweep \
	ablations table

# constraints.txt: the exact versions of the packages that carry the numerics (the results were measured with them)
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev]"
	rm -f $(VENV)/.installed-* && touch $(STAMP)

setup: $(STAMP)

# The whole CPU-backend suite (what CI runs), the slowest tests listed at the end. The test files are spread
# over TEST_JOBS worker processes, each file on one worker (files share compiled programs and fixtures): most
# of a test's time is XLA compiling on one thread, so two workers use a 2-core machine's second core.
# TEST_JOBS=0 runs in this process; more than 2 adds workers that each hold their own JAX and Warp programs.
TEST_JOBS ?= 2
test: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest tests -n $(TEST_JOBS) --dist loadfile --durations=20

# Skip the longer physical-behaviour tests.
test-fast: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest tests -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check src tests experiments

# Env-steps/s of the simulator, Warp and the pure-JAX twin side by side; JSON to experiments/results/.
bench-sim: $(STAMP)
	$(BIN)/python experiments/bench_sim.py $(ARGS)

# Expert demonstrations (dataset + p_hat stats): make experts ENV=cloth_fold_diag N=100 ARGS="--obs image".
ENV ?= cloth_fold_diag
N   ?= 100
experts: $(STAMP)
	$(BIN)/python experiments/experts.py --env $(ENV) --episodes $(N) $(ARGS)

# Train DMfD or a baseline: make train ENV=cloth_fold_diag [OBS=image ALGO=dmfd SEEDS=5 STEPS=... DEVICES=... SET=...].
# SEEDS are vmapped in one program and split over DEVICES devices (default: all visible, reduced to a
# count that divides SEEDS; a resumed run keeps its count).
# On a CPU-only machine the default budget is the small 'cpu' one (minutes); on a GPU, the paper's.
ALGO  ?= dmfd
OBS   ?= state
SEEDS ?= 1
DEVICES ?=
STEPS ?=
RUN   ?= runs/$(ENV)_$(OBS)_$(ALGO)
STEPS_ARG := $(if $(STEPS),--total-env-steps $(STEPS),)
DEVICES_ARG := $(if $(DEVICES),--num-devices $(DEVICES),)
# SET="object.resolution=120": task-spec fields replaced for the run (TrainConfig.env_overrides)
SET ?=
SET_ARG := $(if $(SET),--env-overrides $(SET),)
train: $(STAMP)
	$(BIN)/python experiments/train.py --env $(ENV) --algo $(ALGO) --obs-mode $(OBS) --num-seeds $(SEEDS) \
		--run-dir $(RUN) $(STEPS_ARG) $(DEVICES_ARG) $(SET_ARG) $(ARGS)

# Evaluate a run's last checkpoint (the paper's protocol: 5 seeds x 20 episodes).
CKPT ?= $(RUN)
eval: $(STAMP)
	$(BIN)/python experiments/eval.py --run-dir $(CKPT) $(ARGS)

# Updates/s and env-steps/s of the whole training loop; JSON to experiments/results/.
bench-train: $(STAMP)
	$(BIN)/python experiments/bench_train.py $(ARGS)

bench-render: $(STAMP)
	$(BIN)/python experiments/bench_render.py $(ARGS)

# Env-steps/s of the Gymnasium vector env (NumPy out) beside the functional env's jitted step.
bench-gym: $(STAMP)
	$(BIN)/python experiments/bench_gym.py $(ARGS)

# Seed throughput for 1..N devices (seeds sharded over a mesh); JSON to experiments/results/.
# CPU check of the mechanics only: make bench-scaling ARGS="--host-devices 4"
bench-scaling: $(STAMP)
	$(BIN)/python experiments/bench_scaling.py $(ARGS)

# Seed sweeps over methods (algorithms or ablation names), seeds vmapped per method; results.json,
# learning_curves.png, table.md/.csv in the output folder: make sweep ENV=straighten_rope METHODS="dmfd awac sac" SEEDS=5
METHODS ?= dmfd awac sac
SWEEP_OUT ?= runs/sweep_$(ENV)_$(OBS)
sweep: $(STAMP)
	$(BIN)/python experiments/sweep.py --env $(ENV) --obs-mode $(OBS) --methods $(METHODS) --num-seeds $(SEEDS) \
		--out $(SWEEP_OUT) $(STEPS_ARG) $(ARGS)

# The paper's ablations (Fig. 4) on Straighten Rope, 3 seeds each.
ablations: $(STAMP)
	$(BIN)/python experiments/sweep.py --env straighten_rope --obs-mode state --methods entropy rsi_state \
		--num-seeds 3 --out runs/ablations_state $(STEPS_ARG) $(ARGS)
	$(BIN)/python experiments/sweep.py --env straighten_rope --obs-mode image \
		--methods rsi_image random_crop dataset_size critic_inputs --num-seeds 3 --out runs/ablations_image \
		$(STEPS_ARG) $(ARGS)

# Table I (ours beside the paper's) from every results.json under runs/.
table: $(STAMP)
	$(BIN)/python experiments/make_table.py runs --paper --out runs/table1
