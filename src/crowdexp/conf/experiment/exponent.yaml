# SPEC 9.3: comfort-speed exponent c_e from 1.0 to 2.0 in steps of 0.1 (energy vs c_e).
kind: train
seeds: 8
out_root: outputs/experiments
hparams: outputs/sweeps/default
overrides: [perception=agents, frame=egocentric]
grids:
  circle30:
    overrides: [scenario=circle30, dynamics=polar_vel]
    axes:
      reward.c_e: [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0]
  crossway50:
    overrides: [scenario=crossway50, dynamics=polar_acc]
    axes:
      reward.c_e: [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0]
