# @package _global_
# the hyperparameter-search variant (radius 4 m)
defaults:
  - circle@scenario
  - _self_
scenario:
  name: circle12_r4
  radius: 4.0
