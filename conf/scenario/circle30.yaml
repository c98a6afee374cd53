# @package _global_
scenario:
  name: circle30
  kind: circle
  n_agents: 30
  radius: 6.0
ppo:
  num_envs: 1
