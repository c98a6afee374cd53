# SPEC 9.2 on circle12 (R = 6 m) at the real budget: the reference hyperparameters of
# conf/ppo/reference.yaml unchanged, 1000 iterations, final evaluation on unseen seeds with both
# action modes (8 episodes each, as in study_small). 42 runs of about 37 CPU-minutes each, run as
# a background campaign (docs/experiments.md "The circle12 campaign"): seeds 0 and 1 of every cell first (28
# runs), then seed 2 (14 runs). Finished runs are recorded in the committed tables under
# `results` and never trained again, even on a fresh machine without outputs/; a partial run
# resumes from its checkpoint.
kind: train
seeds: 3
out_root: outputs/experiments
hparams: ""
results: results/study_circle12
ship_policies: true  # each finished run's policy to <results>/policies/ (issue 43)
overrides: [scenario=circle12, ppo.iterations=1000, eval_episodes=8, threads=1]
grids:
  pairs:  # every (dynamics, frame) pair, agent perception
    overrides: [perception=agents]
    axes:
      dynamics: [cart_vel, cart_acc, polar_vel, polar_acc]
      frame: [absolute, relative, egocentric]
  perception:  # the other perception models, egocentric polar_vel (agents is a pairs cell)
    overrides: [frame=egocentric, dynamics=polar_vel]
    axes:
      perception: [rays, hybrid]
