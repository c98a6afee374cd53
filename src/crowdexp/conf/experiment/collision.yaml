# SPEC 9.4: collision penalty c_c (energy, collisions, success rate vs c_c); crossway50 with
# egocentric polar_vel extended up to 20.
kind: train
seeds: 8
out_root: outputs/experiments
hparams: outputs/sweeps/default
overrides: [perception=agents, frame=egocentric, dynamics=polar_vel]
grids:
  circle12:
    overrides: [scenario=circle12]
    axes:
      reward.c_c: [0, 0.001, 0.005, 0.01, 0.05, 0.1, 0.2]
  crossway50:
    overrides: [scenario=crossway50]
    axes:
      reward.c_c: [0, 0.001, 0.005, 0.01, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20]
