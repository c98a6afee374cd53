# @package _global_
# SPEC 2: 20 agents with random starts and goals among 18 pillars (the random kind's defaults)
defaults:
  - random@scenario
  - _self_
scenario:
  name: random20
