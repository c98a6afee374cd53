pair: cart_acc-egocentric
trial: 14
reference: false
reward: 11.154591064453125
energy: 29.23129772186279
overrides:
- ppo.lr=0.00036117275787017703
- ppo.gamma=0.9986602696266185
- ppo.gae_lambda=0.8248691856409983
- ppo.clip_coef=0.09371785901307153
- ppo.target_kl=0.02631649657268334
- ppo.ent_coef=0.02059648695880617
- model.activation=relu
- model.proprio_layers=[32,32]
- model.neighbour_layers=[32,32]
- model.common_layers=[128,128]
- ppo.epochs=20
