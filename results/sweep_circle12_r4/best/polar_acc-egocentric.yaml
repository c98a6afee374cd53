pair: polar_acc-egocentric
trial: 0
reference: true
reward: 10.766797561645507
energy: 28.377588119506836
overrides:
- ppo.lr=8.75e-05
- ppo.gamma=0.99259
- ppo.gae_lambda=0.89111
- ppo.clip_coef=0.14338
- ppo.target_kl=0.01837
- ppo.ent_coef=0.01767
- model.activation=tanh
- model.proprio_layers=[32,32]
- model.neighbour_layers=[64,64,64]
- model.common_layers=[128,128]
- ppo.epochs=20
