pair: cart_vel-egocentric
trial: 17
reference: false
reward: 12.468676929473878
energy: 27.31396499633789
overrides:
- ppo.lr=0.0007646173742615989
- ppo.gamma=0.9582416675784152
- ppo.gae_lambda=0.8829193657841575
- ppo.clip_coef=0.09373090217521271
- ppo.target_kl=0.03441621786029135
- ppo.ent_coef=0.03526739993590967
- model.activation=leaky_relu
- model.proprio_layers=[64,64]
- model.neighbour_layers=[64,64]
- model.common_layers=[64,64,64]
- ppo.epochs=20
