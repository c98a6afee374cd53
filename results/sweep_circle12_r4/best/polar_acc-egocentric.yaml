pair: polar_acc-egocentric
trial: 22
reference: false
reward: 13.954321537017822
energy: 28.754511833190918
overrides:
- ppo.lr=0.00037063974868632385
- ppo.gamma=0.9998419236822599
- ppo.gae_lambda=0.8931072919782717
- ppo.clip_coef=0.09913788811198462
- ppo.target_kl=0.047640636309896775
- ppo.ent_coef=0.019084010434166902
- model.activation=leaky_relu
- model.proprio_layers=[64,64]
- model.neighbour_layers=[64,64]
- model.common_layers=[32,32,32]
- ppo.epochs=20
