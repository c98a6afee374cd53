# the SPEC section 6 reward with its defaults (every coefficient is an override: reward.c_e=2)
defaults:
  - spec
  - _self_
