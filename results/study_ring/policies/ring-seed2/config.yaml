scenario:
  kind: ring
  name: ''
  n_agents: 301
  world_half: 10.0
  density_min: 0.5
  density_max: 4.0
  inner: 2.5
  width: 3.0
  sides: 48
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
  - 32
  - 32
  neighbour_layers:
  - 64
  - 64
  - 64
  common_layers:
  - 128
  - 128
  ray_layers:
  - 64
  - 64
  - 64
  activation: tanh
  pooling: sum
  log_std_init: 0.4
ppo:
  lr: 8.75e-05
  gamma: 0.99259
  gae_lambda: 0.89111
  clip_coef: 0.14338
  target_kl: 0.01837
  ent_coef: 0.01767
  ent_decay: 0.1
  ent_decay_every: 500
  vf_coef: 0.5
  max_grad_norm: 0.5
  epochs: 20
  minibatch_size: 2048
  iterations: 250
  num_envs: 1
  norm_adv: true
  clip_vloss: false
  anneal_lr: false
seed: 2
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
log_every: 10
progress: true
