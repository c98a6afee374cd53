"""The analysis, stage by stage: every source of runs into the run and curves tables (runs), a
study's findings from them (study), every figure and findings file drawn from them (figures),
the pedestrian-science validation (pedestrian), and the simplified reward model of SPEC
section 10 (reward_model)."""
