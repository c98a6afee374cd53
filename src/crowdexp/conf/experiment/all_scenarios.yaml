# SPEC 9.2: every scenario x perception x dynamics x frame, 8 seeds, with each (dynamics, frame)
# pair's best hyperparameters from the sweep (reference ones where no sweep result exists).
# Quick run: crowdexp run experiment=all_scenarios scenario=circle12 seeds=1 ppo.iterations=5
kind: train
seeds: 8
out_root: outputs/experiments
hparams: outputs/sweeps/default
overrides: []
grids:
  all:
    axes:
      scenario: [circle12, crossway50, corridor50, random20]
      perception: [agents, rays, hybrid]
      dynamics: [cart_vel, cart_acc, polar_vel, polar_acc]
      frame: [absolute, relative, egocentric]
