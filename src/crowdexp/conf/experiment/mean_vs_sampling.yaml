# SPEC 9.5: failure modes: the trained policies of `source` (an experiment under out_root, or a
# directory of runs) evaluated with the mean action and with sampled actions -> one CSV.
# Filters: scenario=, perception=, frame=, dynamics=, seed= (comma-separated values).
kind: evaluate
out_root: outputs/experiments
source: all_scenarios
episodes: 16
