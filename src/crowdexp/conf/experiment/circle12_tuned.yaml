# Issue 38's retraining: each egocentric pair's best hyperparameters of the tuning campaign
# (results/sweep_circle12_r4, circle12 at R = 4 m) trained on circle12 (R = 6 m) as in
# study_circle12: 1000 iterations, 8 evaluation episodes per action mode, seeds 0, 1 and 2, the
# same grid cell names (pairs/<dynamics>/egocentric/seed<k>), so that `crowdexp analyze tuning`
# joins them cell by cell with the fixed-hyperparameter runs of results/study_circle12.
# tuned: a pair whose best is the reference trial is not trained again (its runs would be
# study_circle12's: the comparison reuses them), a pair without a best file yet is refused
# (restrict the axis to the pairs that have one: dynamics=cart_vel,cart_acc).
kind: train
tuned: true
seeds: 3
out_root: outputs/experiments
hparams: results/sweep_circle12_r4
results: results/study_circle12_tuned
ship_policies: true  # each finished run's policy to <results>/policies/ (issue 43)
overrides: [scenario=circle12, ppo.iterations=1000, eval_episodes=8, threads=1]
grids:
  pairs:  # the egocentric cells of study_circle12's pairs grid (frame: one value, so the
    # run names spell it as study_circle12's do)
    overrides: [perception=agents]
    axes:
      dynamics: [cart_vel, cart_acc, polar_vel, polar_acc]
      frame: [egocentric]
