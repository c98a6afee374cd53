# @package _global_
# the hyperparameter-search variant (radius 4 m)
scenario:
  name: circle12_r4
  kind: circle
  n_agents: 12
  radius: 4.0
ppo:
  num_envs: 2
