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
pretrain_steps: 4000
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
