# the Deep Sets reference sizes (SPEC section 8) are ModelConfig's defaults (crowdexp.rl.networks)
{}
