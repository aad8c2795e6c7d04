env: pendulum
method: tmcl
preset: smoke
seed: 0
algo: ensemble
model:
  ensemble_size: 2
  num_heads: 3
  hidden_sizes:
  - 32
  - 32
  hidden_decays:
  - 2.5e-05
  - 5.0e-05
  head_decay: 0.0001
  context_len: 10
  context_dim: 10
  context_hidden_sizes:
  - 32
  - 16
  context_at: heads
  context_decay: false
  context_decays:
  - 2.5e-05
  - 5.0e-05
  - 7.5e-05
  max_logvar_init: 0.5
  min_logvar_init: -10.0
  logvar_bound_coef: 0.01
  norm_eps: 1.0e-06
train:
  segment_len: 10
  segments: window
  warmup_iterations: 1
  oracle: true
  epochs: 1
  batch_size: 256
  lr: 0.001
  bootstrap: true
  per_head_mean: true
  cadm_losses: true
  cadm_future_len: 5
  backward_weight: 0.5
  decay_idle_heads: true
  score_chunk: 8192
  compile: false
plan:
  optimizer: cem
  candidates: 16
  elites: 4
  iterations: 2
  alpha: 0.1
  horizon: 5
  particles_per_member: 1
  init_var: 0.25
  selection_len: 10
  head_selection: adaptive
  selection_samples: 20
  average_heads: samples
  selection_context: current
  dtype: float32
  tf32: true
  compile: false
grbal:
  hidden_sizes:
  - 32
  - 32
  past_len: 4
  future_len: 4
  meta_batch: 10
  inner_lr: 0.001
  learn_inner_lr: false
  inner_steps: 1
  first_order: false
  lr: 0.001
  epochs: 2
  early_stop: true
  early_stop_split: persistent
  skip_newest: true
rebal:
  hidden: 16
  lr: 0.01
  epochs: 2
  batch_episodes: 10
  bptt_len: 8
  early_stop: true
  early_stop_split: persistent
  window: 0
  init: tensorflow
  grad_clip: 0.0
pearl:
  latent_dim: 5
  encoder_hidden:
  - 32
  hidden:
  - 32
  - 32
  reward_scale: 5.0
  discount: 0.99
  tau: 0.005
  lr: 0.0003
  kl_weight: 0.1
  meta_batch: 2
  batch_size: 16
  context_batch: 8
  policy_mean_reg: 0.001
  policy_std_reg: 0.001
  init: oyster
  prior_frac: 0.4
  updates_per_step: 0.25
  context_episodes: 2
  task_id: param
  explore_episodes: 1
  explore_actions: deterministic
  eval_z: sample
  eval_context: all
  eval_mode: explore
run:
  iterations: 2
  train_episodes: 2
  random_iterations: 1
  eval_episodes: 1
  test_params: stratified
  eval_train_episodes: 1
  episode_len: 20
  model_error_steps:
  - 1
  - 10
  error_scale: train
  reference_episodes: 10
  exact_reference: true
  num_workers: 1
  envs_per_worker: 2
  device: auto
  learner_gpus: null
  worker_gpus: null
  learner_cpus: null
  worker_cpus: null
  torch_threads: 0
  checkpoint_every: 1
  chunk_timeout_s: 3600.0
