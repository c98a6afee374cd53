# The reduced-budget reproduction of SPEC 9 (one 2-core machine, about 2 hours): four grids, one
# training budget everywhere (the reference hyperparameters of conf/ppo/reference.yaml with a
# higher, linearly annealed learning rate, fewer epochs and 120 iterations; docs/results.md "Findings of
# the reduced study" says how it was chosen). Runs with the same composed config in several grids
# are trained once. Finished runs are recorded in the committed tables under `results` and never
# trained again, even on a fresh machine without outputs/.
kind: train
seeds: 3
out_root: outputs/experiments
hparams: ""
results: results/study_small
overrides: [ppo.lr=1e-3, ppo.anneal_lr=true, ppo.epochs=8, ppo.iterations=120, eval_episodes=8]
grids:
  pairs:  # 9.2 on circle12: every (dynamics, frame) pair, agent perception
    overrides: [scenario=circle12, perception=agents]
    axes:
      dynamics: [cart_vel, cart_acc, polar_vel, polar_acc]
      frame: [absolute, relative, egocentric]
  perception:  # 9.2: the perception models on circle12 and crossway50, egocentric polar_vel
    overrides: [frame=egocentric, dynamics=polar_vel]
    axes:
      scenario: [circle12, crossway50]
      perception: [agents, rays, hybrid]
  collision:  # 9.4: the collision penalty
    seeds: 2
    overrides: [scenario=circle12, perception=agents, frame=egocentric, dynamics=polar_vel]
    axes:
      reward.c_c: [0, 0.05, 1, 20]
  exponent:  # 9.3: the comfort-speed exponent
    seeds: 2
    overrides: [scenario=circle12, perception=agents, frame=egocentric, dynamics=polar_vel]
    axes:
      reward.c_e: [1, 1.92, 3]
