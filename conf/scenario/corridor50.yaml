# @package _global_
scenario:
  name: corridor50
  kind: corridor
  n_agents: 50
  formation: grid
ppo:
  num_envs: 1
