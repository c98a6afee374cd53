# Root config: the schema (crowdexp.config.RunConfig) types every key; groups hold values only.
defaults:
  - run_schema
  - _self_
  - ppo: reference
  - scenario: circle12
  - perception: agents
  - frame: egocentric
  - dynamics: polar_vel
  - reward: default
  - model: deepsets
