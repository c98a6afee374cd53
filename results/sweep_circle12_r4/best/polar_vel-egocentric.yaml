pair: polar_vel-egocentric
trial: 12
reference: false
reward: 14.111997146606445
energy: 27.325785179138183
overrides:
- ppo.lr=0.0005327117544923637
- ppo.gamma=0.9962278153370967
- ppo.gae_lambda=0.8584922661455164
- ppo.clip_coef=0.17052611835325468
- ppo.target_kl=0.024350005286303454
- ppo.ent_coef=0.027169854534157278
- model.activation=leaky_relu
- model.proprio_layers=[64,64]
- model.neighbour_layers=[64,64]
- model.common_layers=[32,32,32]
- ppo.epochs=20
