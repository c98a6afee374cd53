# reference hyperparameters for egocentric + polar_vel (SPEC section 8)
lr: 8.75e-5
gamma: 0.99259
gae_lambda: 0.89111
clip_coef: 0.14338
target_kl: 0.01837
ent_coef: 0.01767
ent_decay: 0.1
ent_decay_every: 500
epochs: 20
minibatch_size: 2048
iterations: 1000
