# Deep Sets reference sizes (SPEC section 8)
proprio_layers: [32, 32]
neighbour_layers: [64, 64, 64]
common_layers: [128, 128]
ray_layers: [64, 64, 64]
activation: tanh
pooling: sum
log_std_init: 0.4
