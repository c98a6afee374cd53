pair: cart_vel-egocentric
trial: 1
reference: false
reward: 12.266457195281982
energy: 26.882110862731935
overrides:
- ppo.lr=0.0006659324028181067
- ppo.gamma=0.9453392288708504
- ppo.gae_lambda=0.8097895716326126
- ppo.clip_coef=0.07025265235362013
- ppo.target_kl=0.03732341909265577
- ppo.ent_coef=0.0168721934875523
- model.activation=leaky_relu
- model.proprio_layers=[64,64]
- model.neighbour_layers=[64,64]
- model.common_layers=[64,64,64]
- ppo.epochs=20
