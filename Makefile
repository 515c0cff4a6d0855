# Two commands set everything up on a fresh machine: `make test` and `make train N=5`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
RUN    := JAX_PLATFORMS=$${JAX_PLATFORMS:-cpu} $(BIN)/python

N      ?= 5
SEEDS  ?= 1
# the network system trained on (envs.registry): navigation (the paper's) or power_grid
SYSTEM ?= navigation
ARGS   ?=
RUN_DIR ?= runs/mad_gnn_n5_s1
EVAL_N ?= 5 7 10 20 50
EPISODES ?= 100

.PHONY: help venv test lint format test-slow train sweep evaluate bench-env bench-train bench-eval bench-large profile-update bench-startup clean

help:
	@echo "make test          create .venv if needed, install, lint (ruff), run the test suite on the CPU"
	@echo "make lint | format ruff's checks | ruff format and its fixes"
	@echo "make train N=5     train the MAD-GNN policy (SYSTEM=power_grid, SEEDS=, ARGS='--key value ...')"
	@echo "make sweep N=5     the 4 variants x 5 seeds of the training-curve figure"
	@echo "make evaluate RUN_DIR=runs/<name>   evaluate a run at N = EVAL_N (default 5 7 10 20 50)"
	@echo "make bench-env     env steps/s table, writes experiments/results/bench_env.json"
	@echo "make bench-train   training-loop env steps/s, both graph modes, writes experiments/results/bench_train.json"
	@echo "make bench-eval    s to evaluate 100 episodes at N = 5..200, writes experiments/results/bench_eval.json"
	@echo "make bench-large   the large-network mode against the dense path to N = 2,000, both systems (bench_eval_*.json)"
	@echo "make profile-update  where one PPO update's time goes, writes experiments/results/profile_update.json"
	@echo "make bench-host    s of host work per segment (imports, a checkpoint, a plot), writes experiments/results/bench_host.json"
	@echo "make bench-startup s to the first update, compilation cache cold and warm, writes experiments/results/bench_startup.json"
	@echo "make bench-time-to-return  minutes for one seed to reach a return (compile included), per config, writes experiments/results/time_to_return.json"
	@echo "make bench-compare BASE=<commit>  this tree's speed against a commit's, interleaved processes, writes experiments/results/compare_<commit>.json"
	@echo "make flops         FLOPs and bytes per env step and update (XLA cost analysis), rates vs a matmul, writes experiments/results/flops.json"
	@echo "make test-slow     the slow tests excluded from the default suite"
	@echo "make paper         train the paper runs (PAPER_STEPS=) and regenerate experiments/RESULTS.md figures and tables"
	@echo "make paper-eval | paper-report | paper-stability | paper-gifs   one part of it, from the runs already trained"
	@echo "make paper-park    keep each paper run under way in .runs-in-flight/ (commit it: it outlives the machine)"
	@echo "make paper-ship    seed 0 of each finished paper run becomes its checkpoint in experiments/checkpoints/"
	@echo "make fig-stability [RUN_OURS=runs/<mad_gnn run>] [RUN_NOSTAB=runs/<no_stability run>]   paper Fig. 1"
	@echo "make gifs RUN_DIR=runs/<name>   one deterministic episode per N as GIFs (ARGS='--n 5 20 --seed 0')"
	@echo "make sustained [SYSTEM=power_grid] [ARGS='--instance ieee39']   faults and model change, every controller on the same episodes"
	@echo "make transfer-density  the navigation policies at N = 5..1000 at constant density (neighbour lists)"
	@echo "make small-gain     how loose the magnitude's gain bound is; the model errors the small-gain condition certifies"
	@echo "make robustness [SYSTEM=power_grid] [ROBUST_RUNS='runs/<mad_gnn run> runs/<no_stability run>']   Theorem 2 measured"

# The environment is (re)built whenever pyproject.toml changes.
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]"
	@touch $(STAMP)

venv: $(STAMP)

test: $(STAMP) lint
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest

# ruff, configured in pyproject.toml: the linter and the formatter's check (`make format` applies it)
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

test-slow: $(STAMP)
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -m slow

train: $(STAMP)
	$(RUN) -m mad_gnn train --system $(SYSTEM) --n $(N) --seeds $(SEEDS) $(ARGS)

bench-env: $(STAMP)
	$(RUN) -m experiments.benchmarks.env $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis $(HOME)/.cache/mad_gnn/xla-tests $(HOME)/.cache/mad_gnn/xla

bench-train: $(STAMP)
	$(RUN) -m experiments.benchmarks.train $(ARGS)

bench-eval: $(STAMP)
	$(RUN) -m experiments.benchmarks.eval $(ARGS)

# the large-network mode against the dense path, N up to 2,000 on both systems (about 20 minutes)
bench-large: $(STAMP)
	$(RUN) -m experiments.benchmarks.eval --graph scene --constant-density --n 5 20 50 100 250 500 1000 2000 \
		--capacity 32 0 --dense-max-n 250 --episodes 20 $(ARGS)
	$(RUN) -m experiments.benchmarks.eval --graph scene --system power_grid --n 10 50 100 250 500 1000 2000 \
		--capacity 16 0 --dense-max-n 500 --episodes 8 $(ARGS)

profile-update: $(STAMP)
	$(RUN) -m experiments.benchmarks.profile_update $(ARGS)

bench-startup: $(STAMP)
	$(RUN) -m experiments.benchmarks.startup $(ARGS)

.PHONY: bench-host
bench-host: $(STAMP)
	$(RUN) -m experiments.benchmarks.host $(ARGS)

.PHONY: bench-time-to-return
bench-time-to-return: $(STAMP)
	$(RUN) -m experiments.benchmarks.time_to_return $(ARGS)

.PHONY: bench-compare
bench-compare: $(STAMP)
	@test -n "$(BASE)" || { echo "usage: make bench-compare BASE=<commit> [ARGS='--cases train:5:1 eval:100']" >&2; exit 2; }
	$(RUN) -m experiments.benchmarks.compare --base $(BASE) $(ARGS)

.PHONY: flops
flops: $(STAMP)
	$(RUN) -m experiments.benchmarks.flops $(ARGS)

evaluate: $(STAMP)
	$(RUN) -m mad_gnn evaluate --run $(RUN_DIR) --n $(EVAL_N) --episodes $(EPISODES)

# The paper's training-curve figure: 4 variants x 5 seeds at N=5, one vmapped program per variant.
VARIANTS ?= mad_gnn no_stability centralized_actor mlp_critic
sweep: $(STAMP)
	for v in $(VARIANTS); do $(RUN) -m mad_gnn train --n $(N) --seeds 5 --variant $$v --name $${v}_n$(N)_s5 $(ARGS) || exit 1; done

# The paper's stability figure (Fig. 1): untrained panel always, trained panel from the given runs.
RUN_OURS ?=
RUN_NOSTAB ?=
.PHONY: fig-stability gifs
fig-stability: $(STAMP)
	$(RUN) -m experiments.paper.fig_stability $(if $(RUN_OURS),--ours $(RUN_OURS)) $(if $(RUN_NOSTAB),--no-stability $(RUN_NOSTAB)) $(ARGS)

gifs: $(STAMP)
	$(RUN) -m mad_gnn gif --run $(RUN_DIR) $(ARGS)

# experiments/RESULTS.md: `make paper` trains the paper's runs (resuming any already there) and
# regenerates every figure and table; the smaller targets reuse the runs already trained.
# PAPER_STEPS is env steps per seed (the paper's budget, 2M: about 5 h per variant of 5 vmapped seeds
# on the 2-core CPU, so the sweep runs for days: rerun `make paper-runs` to resume what is unfinished;
# finished runs are left as they are). Keep PAPER_RUNS_DIR outside the checkout for long runs, e.g.
# `make paper-runs PAPER_RUNS_DIR=~/runs`, and pass the same PAPER_RUNS_DIR to the other paper targets.
# Where a variant has no run there (a fresh clone), they use the checkpoint shipped for it in
# experiments/checkpoints/<variant>_n5 and the curves in experiments/results/paper_curves.json.
# The sweep trains with the shipped runs' schedule, 4 epochs x 8 minibatches; `EPOCHS=2 MINIBATCHES=16
# make paper-runs` trains with the library's default (1.7x faster per update).
PAPER_STEPS ?= 2000000
PAPER_RUNS_DIR ?= runs
# runs trained at once, each on its own cores (experiments/paper/sweep_cpu.sh); 2 on the 2-core CPU trains 1.67x faster
PAPER_LANES ?= 1
# A run under way outlives the machine only if parked: `make paper-park PAPER_RUNS_DIR=~/runs` copies
# each paper run's latest checkpoint into .runs-in-flight/ (commit it); `make paper-runs` puts back
# every parked run that is ahead of its copy in PAPER_RUNS_DIR, then resumes it. Variants whose
# finished run is shipped in experiments/checkpoints/ are not trained again (RETRAIN=1 trains them).
RETRAIN ?=
.PHONY: paper paper-runs paper-eval paper-report paper-stability paper-gifs paper-ship paper-status paper-park
paper: paper-runs paper-eval paper-report paper-stability paper-gifs

paper-runs: $(STAMP)
	STEPS=$(PAPER_STEPS) RUNS_DIR=$(PAPER_RUNS_DIR) LANES=$(PAPER_LANES) RETRAIN=$(RETRAIN) PY=$(BIN)/python experiments/paper/sweep_cpu.sh

# ARGS="--runs <name> ..." parks other runs of PAPER_RUNS_DIR too (probes); `python -m experiments.paper.runs
# unpark --runs-dir ~/runs --runs <name>` puts them back
paper-park: $(STAMP)
	$(RUN) -m experiments.paper.runs park --runs-dir $(PAPER_RUNS_DIR) $(ARGS)

paper-eval: $(STAMP)
	$(RUN) -m experiments.paper.evaluate --runs-dir $(PAPER_RUNS_DIR) $(ARGS)

paper-report: $(STAMP)
	$(RUN) -m experiments.paper.report --runs-dir $(PAPER_RUNS_DIR)

paper-stability: $(STAMP)
	$(RUN) -m experiments.paper.fig_stability --runs-dir $(PAPER_RUNS_DIR) --episodes 8

# seed 0 of each finished paper run replaces its checkpoint in experiments/checkpoints/ (ARGS=--partial: unfinished too)
paper-ship: $(STAMP)
	$(RUN) -m experiments.paper.runs ship --runs-dir $(PAPER_RUNS_DIR) $(ARGS)

paper-status: $(STAMP)
	$(RUN) -m experiments.paper.runs status --runs-dir $(PAPER_RUNS_DIR)

paper-gifs: $(STAMP)
	$(RUN) -m experiments.paper.gifs --runs-dir $(PAPER_RUNS_DIR) --n 5 20 --seed 0

# Theorem 2 measured on SYSTEM (navigation or power_grid): topology faults, weight perturbations,
# model mismatch, disturbance scale, for untrained policies or the given runs; deterministic
# directions, then ours with the adversarial direction (|D| = 1 opposite the base controller).
# Writes experiments/results/robustness*.{json,md,png} (the power grid's: robustness_power_grid*).
ROBUST_RUNS ?=
.PHONY: robustness
robustness: $(STAMP)
	$(RUN) -m experiments.paper.robustness --system $(SYSTEM) $(if $(ROBUST_RUNS),--run $(ROBUST_RUNS)) $(ARGS)
	$(RUN) -m experiments.paper.robustness --system $(SYSTEM) --directions adversarial $(if $(ROBUST_RUNS),--run $(ROBUST_RUNS)) $(ARGS)

# Sustained disturbances and model change (experiments/RESULTS.md, its section): every controller on
# the same episodes of each scenario of SYSTEM; ARGS="--instance ieee39", "--ours RUN", "--washout 0.5".
.PHONY: sustained
sustained: $(STAMP)
	$(RUN) -m experiments.paper.sustained --system $(SYSTEM) $(ARGS)

.PHONY: transfer-density
transfer-density: $(STAMP)
	$(RUN) -m experiments.paper.transfer_density $(ARGS)

.PHONY: small-gain
small-gain: $(STAMP)
	$(RUN) -m experiments.paper.small_gain $(ARGS)

# Power-grid frequency control (experiments/RESULTS.md, its section): training curves, the comparison with
# droop and the centralized LQR at N = 10 ... 200 and on ieee39, stability under faults, from the latest
# checkpoints of the two power-grid runs in PG_RUNS_DIR. Writes experiments/results/power_grid*.
PG_RUNS_DIR ?= $(HOME)/runs
PG_OURS ?= $(PG_RUNS_DIR)/power_grid_mad_gnn_n10_s3
PG_NOSTAB ?= $(PG_RUNS_DIR)/power_grid_no_stability_n10_s3
.PHONY: power-grid-results
power-grid-results: $(STAMP)
	$(RUN) -m experiments.paper.power_grid --ours $(PG_OURS) --no-stability $(PG_NOSTAB) $(ARGS)
