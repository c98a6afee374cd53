# the reference hyperparameters for egocentric + polar_vel (SPEC section 8) are PPOConfig's
# defaults (crowdexp.rl.ppo); a preset beside this one lists only what it changes
{}
