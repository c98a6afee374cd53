# @package _global_
# a very large random crowd: 10,000 agents, starts and goals uniform in a 152 m x 152 m square
# (0.43 agents/m^2, as crowd1000) of a 154 m x 154 m world
defaults:
  - random@scenario
  - _self_
scenario:
  name: crowd10000
  n_agents: 10000
  half_size: 76.0
  pillars: 0
  world_half: 77.0
