# @package _global_
scenario:
  name: random20
  kind: random
  n_agents: 20
  half_size: 4.0
  pillars: 18
ppo:
  num_envs: 2
