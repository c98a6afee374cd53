"""The analysis, stage by stage: run directories into tables and figures (runs), a study's
committed tables into its findings and figures (study), the pedestrian-science validation
(pedestrian), and the simplified reward model of SPEC section 10 (reward_model)."""
