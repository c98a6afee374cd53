# @package _global_
scenario:
  name: crossway50
  kind: crossway
  n_agents: 50
  formation: grid
ppo:
  num_envs: 1
