train:
  algo: didrive
  data: runs/study-v2/seed4/dataset
  out: runs/study-v2/seed4/train/didrive
  steps: 24000
  seed: 4
  reward_scale: 0.05
  validation_fraction: 0.1
  log_every: 500
  checkpoint_every: 2400
  keep_checkpoints: 2
  keep_steps: []
  threads: 1
  data_parallel: 1
  precision: float32
  compile: false
  optimizer: adam
  weight_decay: 0.0
  device: cpu
  progress: false
  eval_every: 4000
  eval_episodes: 3
  eval_map: town03
  eval_vehicles: 40
  eval_suite: null
  eval_suite_instances: 5
  eval_max_steps: 200
  eval_seed: 0
  eval_loss_every: 100
  eval_loss_samples: 1024
  existing: overwrite
algorithm:
  diffusion:
    steps: 15
    beta_min: 0.1
    beta_max: 10.0
    sampler: ddpm
    sample_steps: null
    clip_denoised: true
  rhdif:
    width: 128
    hidden: 256
    blocks: 2
    time_dim: 32
  rgse:
    enabled: true
    tau_long: 30.0
    tau_lat: 4.0
    kappa1: 5.0
    kappa2: 1.0
    c_base: 0.5
    risk_hidden: 64
    risk_input: paper
    ttc_scale: 2.5
  cmcm:
    enabled: true
    heads: 4
    reduction: 4
  critic:
    hidden:
    - 256
    - 256
    activation: relu
    layer_norm: false
  value:
    hidden:
    - 256
    - 256
    activation: relu
    layer_norm: true
  guidance:
    time_dim: 32
    net:
      hidden:
      - 256
      - 256
      - 256
      activation: silu
      layer_norm: false
    action_repeat: 32
  dice_enabled: true
  batch_size: 256
  pretrain_steps: 16000
  behaviour_lr: 0.0003
  critic_lr: 0.0003
  value_lr: 4.0e-05
  guidance_lr: 0.0003
  gamma: 0.99
  critics: 16
  candidates: 32
  selection: first
  selection_k: 1.0
  steering_probe_every: 10
  tau: 0.005
  eta: 0.995
  dice_units: relative
  alpha: 0.05
  c_clip: 10.0
  lambda_v: 0.001
  lambda_var: 0.001
  lambda_mean: 0.001
  w_max: 100.0
  clamp_at_zero: true
  value_states: dataset
  guidance_scale: 1.0
  guidance_copies: 4
  critic_action_repeat: 32
  q_aggregate: mean
  stage2_behaviour: false
  grad_clip: null
  acting:
    inference_dtype: float32
    inference_compile: false
git_revision: d7974be1c61488e0e6ced65ded2984c8eadbfa22
dataset_fingerprint: 739eee27fe1105d0
package_versions:
  didrive: 0.1.0
  numpy: 2.4.6
  torch: 2.13.0+cpu
  gymnasium: 1.4.0
  highway-env: 1.12.1
  h5py: 3.16.0
  ray: 2.61.0
reward_scale_applied: 0.05
