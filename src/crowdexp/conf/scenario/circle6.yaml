# @package _global_
# a small circle for quick learning checks
defaults:
  - circle@scenario
  - _self_
scenario:
  name: circle6
  n_agents: 6
  radius: 3.0
