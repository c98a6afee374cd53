# crowdexp — `make help` lists the targets.
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
export PYTHONUNBUFFERED := 1

.PHONY: help install test test-fast lint format bench bench-ppo bench-baselines bench-crowds validate cuda-check figures reward-model study campaign campaign-figures study-figures sweep-demo sweep-demo-none sweep-demo-median sweep-demo-figures hashes clean

help: ## list the targets
	@grep -hE '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN{FS=":.*## "}{printf "  %-14s %s\n", $$1, $$2}'

install: ## create .venv and install crowdexp with its test, postgres and dask extras (CPU torch)
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,postgres,dask]'

# pytest-xdist: one test process per core (TEST_WORKERS=0 runs them in this process)
TEST_WORKERS ?= 2

test: ## run the whole test suite (the CI command), TEST_WORKERS processes
	$(BIN)/pytest -q -n $(TEST_WORKERS)

test-fast: ## skip the slow tests (learning, sweeps), TEST_WORKERS processes
	$(BIN)/pytest -q -n $(TEST_WORKERS) -m "not slow"

lint: ## ruff lint and format check
	$(BIN)/ruff check src tests
	$(BIN)/ruff format --check src tests

format: ## ruff format and autofix
	$(BIN)/ruff format src tests
	$(BIN)/ruff check --fix src tests

bench: ## simulator throughput table -> results/bench/sim_cpu.csv
	$(BIN)/crowdexp bench what=sim out=results/bench

bench-ppo: ## circle12 training throughput vs the learner bound -> results/bench/ppo_cpu.csv
	$(BIN)/crowdexp bench what=ppo out=results/bench

bench-baselines: ## ORCA, social force, cfsm throughput (crowd1000 too) -> results/bench/baselines_cpu.csv
	$(BIN)/crowdexp bench what=baselines out=results/bench

bench-crowds: ## crowd1000 and crowd10000 at B=1 -> results/bench/crowds/sim_cpu.csv
	$(BIN)/crowdexp bench scenarios=crowd1000,crowd10000 batches=1 perceptions=physics,agents out=results/bench/crowds

validate: ## pedestrian-science checks of the baselines and the demo policy -> results/validation/
	$(BIN)/crowdexp validate all policy=orca,social_force,cfsm,outputs/demo/circle6 n_jobs=3 out=results/validation

cuda-check: ## on a GPU machine: the CUDA tests, then simulator and training throughput on cuda
	$(BIN)/pytest -q -k "cuda or CUDA" tests
	$(BIN)/crowdexp bench what=sim device=cuda scenarios=circle12,crossway50 batches=64,256,1024
	$(BIN)/crowdexp bench what=ppo device=cuda iterations=2
	$(BIN)/crowdexp train device=cuda scenario=circle6 ppo.iterations=3 out_root=outputs/cuda-check

reward-model: ## reward-model analysis (SPEC section 10) -> results/figures/reward_model_*
	$(BIN)/crowdexp analyze reward-model out_dir=results/figures

figures: ## every figure that the existing runs allow -> results/figures/, and the study's
	$(BIN)/crowdexp analyze reward-model out_dir=results/figures
	$(BIN)/crowdexp figures out=results/figures tables=results/tables
	$(MAKE) study-figures

study: ## the reduced study (SPEC 9 on a 2-core budget; resumable) -> results/study_small/
	$(BIN)/crowdexp run experiment=study_small n_jobs=2

campaign: ## the circle12 study at the real budget (42 runs, ~26 CPU-hours; resumable; JOBS=2) -> results/study_circle12/
	$(BIN)/crowdexp run experiment=study_circle12 n_jobs=$(or $(JOBS),1)

campaign-figures: ## the campaign's figures and findings, beside the reduced study's -> results/study_circle12/figures/
	$(BIN)/crowdexp analyze study results=results/study_circle12 compare=results/study_small

study-figures: ## the reduced study's figures and findings from its committed tables alone
	$(BIN)/crowdexp analyze study results=results/study_small out=results/study_small/figures

# the measured sweep: one pair, the SPEC 9.1 space, the same trials and sampler seed with and
# without pruning, each one worker on one core, the two side by side (make -j2); about 2
# CPU-hours in all (README: "Measured sweep")
SWEEP_DEMO_DIR ?= outputs/sweeps/demo
SWEEP_DEMO_RESULTS ?= results/sweep_demo
SWEEP_DEMO_BUDGET ?= trials=30 ppo.iterations=60
SWEEP_DEMO_PRUNER ?= pruner=median pruner.n_startup_trials=5 pruner.n_warmup_steps=20
SWEEP_DEMO_RUN := $(BIN)/crowdexp sweep name=demo pairs=polar_vel:egocentric sampler_seed=0 \
	worker=0 n_workers=1 threads=1 $(SWEEP_DEMO_BUDGET)

sweep-demo: ## sweep with and without pruning, side by side (~1 CPU-hour each; resumable) -> results/sweep_demo/
	$(MAKE) -j2 sweep-demo-none sweep-demo-median
	$(BIN)/crowdexp analyze sweep results=$(SWEEP_DEMO_RESULTS) \
		'sweeps=[none:$(SWEEP_DEMO_DIR)-none,median:$(SWEEP_DEMO_DIR)-median]'

sweep-demo-none sweep-demo-median: sweep-demo-%: # one of the two sweeps of sweep-demo
	$(SWEEP_DEMO_RUN) dir=$(SWEEP_DEMO_DIR)-$* $(if $(filter none,$*),pruner=none,$(SWEEP_DEMO_PRUNER))

sweep-demo-figures: ## the sweep demo's top-5 bars and summary from its committed tables
	$(BIN)/crowdexp analyze sweep results=$(SWEEP_DEMO_RESULTS)

hashes: ## seeded fingerprints of the simulator and of training (compare two commits: a redesign moves none)
	$(BIN)/python tests/hashes.py

clean: ## remove caches (keeps outputs/)
	rm -rf .pytest_cache .ruff_cache .hypothesis
