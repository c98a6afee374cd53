# @package _global_
# SPEC 2: two groups of 25 walk towards each other in a 4 m wide corridor
defaults:
  - corridor@scenario
  - _self_
scenario:
  name: corridor50
