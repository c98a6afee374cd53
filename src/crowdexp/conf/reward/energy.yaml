# pay -E_t dt per decision instead of the comfort-speed and urgency terms
defaults:
  - spec
  - _self_
energy: true
