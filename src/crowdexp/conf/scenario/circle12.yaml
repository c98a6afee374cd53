# @package _global_
# SPEC 2: 12 agents on a 6 m circle walk to the antipodes (the circle kind's defaults)
defaults:
  - circle@scenario
  - _self_
scenario:
  name: circle12
