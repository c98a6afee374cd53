# @package _global_
# a large random crowd: 1,000 agents, starts and goals uniform in a 48 m x 48 m square
# (0.43 agents/m^2) of a 50 m x 50 m world
defaults:
  - random@scenario
  - _self_
scenario:
  name: crowd1000
  n_agents: 1000
  half_size: 24.0
  pillars: 0
  world_half: 25.0
