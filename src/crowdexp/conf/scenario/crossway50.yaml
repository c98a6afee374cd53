# @package _global_
# SPEC 2: two groups of 25 cross in two 4 m wide corridors
defaults:
  - crossway@scenario
  - _self_
scenario:
  name: crossway50
