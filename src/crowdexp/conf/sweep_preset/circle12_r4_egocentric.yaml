# The SPEC 9.1 sweep at the real budget on the four egocentric pairs (the tuning campaign,
# docs/sweep.md "The tuning campaign"): circle12 R = 4 m, agent perception, the SPEC 9.1 space
# (conf/sweep/spec.yaml) with ppo.epochs fixed at 20 (a deviation from SPEC, to bound the cost),
# 1000 iterations per trial, TPE with sampler seed 0, 20 trials per pair.
#   - trial 0 of every pair is the reference hyperparameters (enqueue=reference);
#   - median pruning once 5 trials have finished, after a warm-up of a quarter of the run;
#   - every trial lands in results/sweep_circle12_r4/ (trials.csv, intermediate.parquet,
#     studies.json), from which a fresh machine's empty journal is rebuilt.
# `crowdexp sweep preset=circle12_r4_egocentric` (any option typed after it wins).
name: circle12_r4
dir: outputs/sweeps/circle12_r4
results: results/sweep_circle12_r4
pairs: [cart_vel:egocentric, cart_acc:egocentric, polar_vel:egocentric, polar_acc:egocentric]
trials: 20
sampler_seed: 0
enqueue: reference
pruner: median
pruner_params: {n_startup_trials: 5, n_warmup_steps: 250}
overrides: [ppo.iterations=1000, ppo.epochs=20, eval_episodes=8, threads=1]
