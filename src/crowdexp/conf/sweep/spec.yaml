# The search space of `crowdexp sweep` (SPEC section 9.1), the default `space=spec`.
#
# One entry per searched hyperparameter, in the order of the trial overrides:
#   key:       the config key it sets (ppo.lr, model.activation, ...; not dynamics, frame,
#              run_dir, out_root, resume, overwrite or seeds, which the sweep sets itself)
#   kind:      float | int | categorical
#   low, high: the range of a float or int; log: true samples it on a log scale
#   choices:   the values of a categorical
#   transform: one_minus (the key gets 1 - value: gamma from 1 - gamma) or
#              layers (a choice 64x64 sets the key to [64, 64])
#
# Your own space: copy this file to conf/sweep/<name>.yaml and run `crowdexp sweep space=<name>`
# (or `space=path/to/file.yaml`). One entry on the command line: space.<name>=[low,high],
# space.<name>=[a,b] (choices), space.<name>=<value> (fixed), space.<name>.<field>=<value>,
# ~space.<name> (not searched) and '+space.<name>={key: ...,kind: ...,...}' (one more; quoted,
# or the shell expands the braces).
lr: {key: ppo.lr, kind: float, low: 1.0e-5, high: 1.0e-2, log: true}
one_minus_gamma: {key: ppo.gamma, kind: float, low: 1.0e-4, high: 0.1, log: true, transform: one_minus}
gae_lambda: {key: ppo.gae_lambda, kind: float, low: 0.8, high: 1.0}
clip_coef: {key: ppo.clip_coef, kind: float, low: 0.05, high: 0.2}
target_kl: {key: ppo.target_kl, kind: float, low: 0.01, high: 0.05}
ent_coef: {key: ppo.ent_coef, kind: float, low: 0.0, high: 0.05}
epochs: {key: ppo.epochs, kind: int, low: 15, high: 40}
activation: {key: model.activation, kind: categorical, choices: [relu, leaky_relu, tanh]}
proprio_layers:
  {key: model.proprio_layers, kind: categorical, transform: layers,
   choices: [32x32, 64x64, 128x128, 32x32x32, 64x64x64]}
neighbour_layers:
  {key: model.neighbour_layers, kind: categorical, transform: layers,
   choices: [32x32, 64x64, 128x128, 32x32x32, 64x64x64]}
common_layers:
  {key: model.common_layers, kind: categorical, transform: layers,
   choices: [32x32, 64x64, 128x128, 32x32x32, 64x64x64]}
