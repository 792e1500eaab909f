preset: cai-all-es-pipe
env: FetchPickAndPlace-v4
seed: 0
episodes: 3200
algo: ddpg
n_envs: 1
torch_threads: 1
progress_bar: false
agent:
  learning_rate: 0.001
  gamma: 0.98
  tau: 0.05
  batch_size: 256
  gradient_steps: 20
  buffer_size: 500000
  warmup_episodes: 200
  action_noise_sigma: 0.2
  random_eps: 0.0
  net_arch:
  - 256
  - 256
  - 256
  norm_obs: true
  clip_obs: 5.0
  action_l2_penalty: 1.0
  q_target_clip: sparse
  device: auto
her:
  enabled: true
  n_sampled_goal: 4
  goal_selection_strategy: future
cai:
  prioritization: rank
  alpha: 1.0
  bonus: true
  bonus_scale: 0.2
  max_score: 2.0
  reward_max: 0.0
  extrinsic_scale: 1.0
  active: true
  active_eps: 0.3
  n_candidates: 32
  active_compile: false
  n_actions: 32
  target_scale: 50.0
  hidden_sizes:
  - 256
  - 256
  - 256
  - 256
  activation: tanh
  input_norm: true
  spectral_norm_hidden: false
  min_var: 1.0e-08
  max_var: 200.0
  model_lr: 0.0008
  model_batch_size: 500
  model_precision: auto
  model_fused_adam: true
  train_every: 100
  first_round: 200
  schedule:
  - - 0
    - 40000
    - 0.0
  - - 200
    - 10000
    - 0.0
  - - 1200
    - 10000
    - 0.25
  - - 5200
    - 5000
    - 0.25
  schedule_end: 10200
  recent_episodes: 100
  early_stopping: true
  validation_every: 1000
  validate_first: false
  restore_best: false
  validation_size: 5000
  patience: 2
  min_delta: 0.01
  rescore_newest_only: 1000
  device: auto
  pipeline: true
  round_lag: 90
  worker_threads: 1
replay:
  prioritization: none
  per_alpha: 0.6
  per_beta: 0.4
  per_beta_episodes: 20000
  per_eps: 1.0e-06
  ebp_clip: 0.5
  ebp_delta_t: null
  ebp_g: 9.81
  ebp_mass: 1.0
eval:
  every_episodes: 200
  n_episodes: 100
  stop_at_success: null
  stop_consecutive: 1
checkpoint:
  every_episodes: 400
  save_buffer: true
