# Issue 43: PPO trained in the fundamental diagram's own closed ring (scenario=ring: the walls and
# starts of `crowdexp validate fd`, goals 3 m ahead along the ring, one density per reset drawn
# over 0.5-4 /m^2, 38-301 agents), with the main job's choices (agent perception, egocentric,
# polar_vel, the reference hyperparameters), 3 seeds. The budget: one ring environment gives
# 7,600-60,200 samples per iteration (about 34,000, 3.4 times the top of SPEC 8's 4,800-10,000),
# and the PPO update of 20 epochs costs about 29 CPU-s per iteration here; 250 iterations are about
# 8.5 million samples per run, as many as 1000 reference iterations of 8,500, and about 2 CPU-hours
# (issue 43's budget: about 6 CPU-hours for the three). docs/validation.md "The learned crowd in
# the ring". Finished runs are recorded under `results` and their policies shipped there.
kind: train
seeds: 3
out_root: outputs/experiments
hparams: ""
results: results/study_ring
ship_policies: true
overrides: [scenario=ring, ppo.iterations=250, eval_episodes=8, threads=1]
grids:
  ring:
    overrides: [perception=agents, frame=egocentric, dynamics=polar_vel]
