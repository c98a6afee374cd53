# @package _global_
defaults:
  - circle@scenario
  - _self_
scenario:
  name: circle30
  n_agents: 30
