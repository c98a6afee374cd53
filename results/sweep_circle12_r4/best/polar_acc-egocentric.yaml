pair: polar_acc-egocentric
trial: 4
reference: false
reward: 13.469330654144287
energy: 28.544799728393556
overrides:
- ppo.lr=0.0001585293677836402
- ppo.gamma=0.9995888451592788
- ppo.gae_lambda=0.8573585075722756
- ppo.clip_coef=0.13959622606762578
- ppo.target_kl=0.04398019886864368
- ppo.ent_coef=0.004847727069368624
- model.activation=leaky_relu
- model.proprio_layers=[32,32,32]
- model.neighbour_layers=[64,64]
- model.common_layers=[32,32,32]
- ppo.epochs=20
