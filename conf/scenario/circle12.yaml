# @package _global_
scenario:
  name: circle12
  kind: circle
  n_agents: 12
  radius: 6.0
ppo:
  num_envs: 2
