# crowdexp — `make help` lists the targets.
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
export PYTHONUNBUFFERED := 1

.PHONY: help install docs test test-fast lint format bench bench-ppo bench-baselines bench-crowds validate cuda-check figures run-figures validation-figures reward-model study campaign campaign-figures tuned tuned-figures ring validate-ring study-figures sweep-demo sweep-demo-none sweep-demo-median sweep-demo-figures sweep-campaign sweep-campaign-figures hashes clean

help: ## list the targets
	@grep -hE '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN{FS=":.*## "}{printf "  %-14s %s\n", $$1, $$2}'

install: ## create .venv and install crowdexp with its test, postgres, dask, slurm and docs extras (CPU torch)
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,postgres,dask,slurm,docs]'

# pytest-xdist: one test process per core (TEST_WORKERS=0 runs them in this process)
TEST_WORKERS ?= 2

test: ## run the whole test suite (the CI command), TEST_WORKERS processes
	$(BIN)/pytest -q -n $(TEST_WORKERS)

test-fast: ## skip the slow tests (learning, sweeps), TEST_WORKERS processes
	$(BIN)/pytest -q -n $(TEST_WORKERS) -m "not slow"

docs: ## build the manual (docs/, mkdocs.yml) into site/, strict: a broken link or reference fails
	$(BIN)/mkdocs build --strict -d site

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

validate: ## pedestrian-science checks of the baselines and the shipped policies -> results/validation/
	$(BIN)/crowdexp validate all policy=orca,social_force,cfsm,circle6_demo,circle12_main n_jobs=3 out=results/validation

RING_POLICIES ?= results/study_ring/policies/ring-seed0,results/study_ring/policies/ring-seed1,results/study_ring/policies/ring-seed2
validate-ring: ## the fundamental diagram of the ring-trained policies (make ring's 3 seeds, shipped in results/study_ring) -> results/validation/ring/
	$(BIN)/crowdexp validate fd policy=$(RING_POLICIES) n_jobs=2 out=results/validation/ring

cuda-check: ## on a GPU machine: the CUDA tests, then simulator and training throughput on cuda
	$(BIN)/pytest -q -k "cuda or CUDA" tests
	$(BIN)/crowdexp bench what=sim device=cuda scenarios=circle12,crossway50 batches=64,256,1024
	$(BIN)/crowdexp bench what=ppo device=cuda iterations=2
	$(BIN)/crowdexp train device=cuda scenario=circle6 ppo.iterations=3 out_root=outputs/cuda-check

reward-model: ## reward-model analysis (SPEC section 10) -> results/figures/reward_model_*
	$(BIN)/crowdexp analyze reward-model out_dir=results/figures

# `make figures` rewrites every committed figure, table and findings file under results/ that is
# drawn from committed tables, from those tables alone (no training, no simulation; the scene
# pictures only reset an environment): the reward model, the scene pictures, the reduced study,
# the circle12 campaign (beside the reduced study), both sweep demos, the tuning campaign (once
# results/sweep_circle12_r4/trials.csv is committed), tuned against fixed hyperparameters (once
# results/study_circle12_tuned/final.csv is) and the validation figures. A minute or two;
# on a clean checkout the tree is clean afterwards, byte for byte (tests/test_make_figures.py).
# Not part of it, as they need trained runs or simulations (each made by):
#   results/figures/demo_circle6_trajectory.png   the circle6 training of docs/results.md "Does it learn?"
#       (run_dir=outputs/demo/circle6), then `crowdexp render outputs/demo/circle6`: its
#       trajectory.png
#   results/figures/main_circle12_trajectory.png  `crowdexp train` (the main job), then
#       `crowdexp render RUN_DIR`: its trajectory.png
#   results/train/circle12_reference_summary.json the main job's summary.json
#   results/validation/*.csv                      make validate (it draws the figures as well)
#   results/validation/ring/*.csv                 make validate-ring (its figure as well)
#   results/bench/                                make bench, bench-ppo, bench-baselines, bench-crowds
#   results/study_small/, results/study_circle12/ tables: make study, make campaign
#   results/sweep_demo/, results/sweep_demo_small/ tables: make sweep-demo (docs/sweep.md: "Measured sweep")
#   results/sweep_circle12_r4/trials.csv          make sweep-campaign
#   results/study_circle12_tuned/                 tables: make tuned
#   results/study_ring/                           tables and policies: make ring
#   results/study_*/policies/<run>/               each ship_policies preset's runs, as it records them
#   results/policies/<name>/                      `crowdexp export RUN_DIR name=<name> out=results/policies`
figures: ## every figure, table and findings file under results/ drawn from committed tables
	$(BIN)/crowdexp analyze reward-model out_dir=results/figures
	$(BIN)/crowdexp show overview=true out=results/figures/scenarios.png
	$(BIN)/crowdexp show scenario=crossway50 perception=rays agent=0 \
		out=results/figures/scene_crossway50_rays.png
	$(BIN)/crowdexp show scenario=random20 perception=agents agent=0 \
		out=results/figures/scene_random20_agents.png
	$(MAKE) study-figures campaign-figures validation-figures sweep-demo-figures
	$(MAKE) sweep-demo-figures SWEEP_DEMO_RESULTS=results/sweep_demo_small
	$(if $(wildcard results/sweep_circle12_r4/trials.csv),$(MAKE) sweep-campaign-figures)
	$(if $(wildcard results/study_circle12_tuned/final.csv),$(MAKE) tuned-figures)

run-figures: ## tables and every figure that the run directories under outputs/ allow -> outputs/
	$(BIN)/crowdexp figures out=outputs/figures tables=outputs/tables

validation-figures: ## fd.png and bottleneck.png from the committed results/validation/*.csv (and ring/)
	$(BIN)/crowdexp analyze validation results=results/validation
	$(if $(wildcard results/validation/ring/fd.csv),$(BIN)/crowdexp analyze validation results=results/validation/ring)

study: ## the reduced study (SPEC 9 on a 2-core budget; resumable) -> results/study_small/
	$(BIN)/crowdexp run experiment=study_small n_jobs=2

campaign: ## the circle12 study at the real budget (42 runs, ~26 CPU-hours; resumable; JOBS=2) -> results/study_circle12/
	$(BIN)/crowdexp run experiment=study_circle12 n_jobs=$(or $(JOBS),1)

campaign-figures: ## the campaign's figures and findings, beside the reduced study's -> results/study_circle12/figures/
	$(BIN)/crowdexp analyze study results=results/study_circle12 compare=results/study_small

# issue 38's retraining: each egocentric pair's best of the tuning campaign trained on circle12
# (R = 6 m) as the campaign's cells, seeds 0-2 at 1000 iterations (conf/experiment/circle12_tuned.yaml):
# 12 runs, less the pairs whose best is the reference trial (their runs are the campaign's).
# Refused while a pair has no best file; TUNED_PAIRS=cart_vel,cart_acc runs the ready ones.
# Resumable, also on a fresh machine from the committed results/study_circle12_tuned/; JOBS runs
tuned: ## each pair's tuned best on circle12 (12 runs, ~11 CPU-hours; resumable; JOBS=2) -> results/study_circle12_tuned/
	$(BIN)/crowdexp run experiment=circle12_tuned n_jobs=$(or $(JOBS),1) \
		$(if $(TUNED_PAIRS),dynamics=$(TUNED_PAIRS))

ring: ## PPO trained in the closed ring, 3 seeds x 250 iterations (~6 CPU-hours; resumable; JOBS=3) -> results/study_ring/
	$(BIN)/crowdexp run experiment=ring n_jobs=$(or $(JOBS),1) log_every=10

tuned-figures: ## tuned against fixed hyperparameters, cell by cell, from the committed tables -> results/study_circle12_tuned/figures/
	$(BIN)/crowdexp analyze tuning fixed=results/study_circle12 tuned=results/study_circle12_tuned \
		hparams=results/sweep_circle12_r4

study-figures: ## the reduced study's figures and findings from its committed tables alone
	$(BIN)/crowdexp analyze study results=results/study_small out=results/study_small/figures

# the measured sweep: one pair, the SPEC 9.1 space, the same trials and sampler seed with and
# without pruning, each one worker on one core, the two side by side (make -j2); about 2
# CPU-hours in all (docs/sweep.md: "Measured sweep")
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

# the tuning campaign (issue 38): SPEC 9.1 at the real budget on the four egocentric pairs,
# 20 trials each (conf/sweep_preset/circle12_r4_egocentric.yaml); resumable, also on a fresh
# machine from the committed results/sweep_circle12_r4/; JOBS worker processes (default 1)
sweep-campaign: ## the tuning campaign (80 trials, ~30-45 CPU-hours; resumable; JOBS=2) -> results/sweep_circle12_r4/
	$(BIN)/crowdexp sweep preset=circle12_r4_egocentric n_workers=$(or $(JOBS),1)

sweep-campaign-figures: ## the tuning campaign's top-5 bars, best/, progress and summary from its committed tables
	$(BIN)/crowdexp analyze sweep results=results/sweep_circle12_r4 trials=20

hashes: ## seeded fingerprints of the simulator and of training (compare two commits: a redesign moves none)
	$(BIN)/python tests/hashes.py

clean: ## remove caches (keeps outputs/)
	rm -rf .pytest_cache .ruff_cache .hypothesis
