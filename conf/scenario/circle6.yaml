# @package _global_
# a small circle for quick learning checks
scenario:
  name: circle6
  kind: circle
  n_agents: 6
  radius: 3.0
ppo:
  num_envs: 4
