scenario:
  kind: circle
  name: circle12
  n_agents: 12
  world_half: 10.0
  radius: 6.0
  noise: 0.5
  pillars: 0
perception:
  kind: agents
  k_neighbours: 10
  sight_radius: 10.0
frame:
  kind: egocentric
dynamics:
  kind: polar_vel
reward:
  kind: spec
  c_g: 10.0
  c_p: 1.0
  c_v: 0.75
  c_e: 1.0
  c_c: 0.05
  c_t: 0.005
  v_0: 1.33
  energy: false
  e_s: 2.23
  e_w: 1.26
model:
  proprio_layers:
  - 64
  - 64
  neighbour_layers:
  - 64
  - 64
  common_layers:
  - 32
  - 32
  - 32
  ray_layers:
  - 64
  - 64
  - 64
  activation: leaky_relu
  pooling: sum
  log_std_init: 0.4
ppo:
  lr: 0.0005327117544923637
  gamma: 0.9962278153370967
  gae_lambda: 0.8584922661455164
  clip_coef: 0.17052611835325468
  target_kl: 0.024350005286303454
  ent_coef: 0.027169854534157278
  ent_decay: 0.1
  ent_decay_every: 500
  vf_coef: 0.5
  max_grad_norm: 0.5
  epochs: 20
  minibatch_size: 2048
  iterations: 1000
  num_envs: 2
  norm_adv: true
  clip_vloss: false
  anneal_lr: false
seed: 1
seeds: 1
n_jobs: -1
threads: 1
device: cpu
max_steps: 200
out_root: outputs/runs
run_dir: null
resume: false
overwrite: false
checkpoint_every: 25
eval_episodes: 8
log_every: 100
progress: true
