train:
  algo: cql
  data: runs/study-v2/seed4/dataset
  out: runs/study-v2/seed4/train/cql
  steps: 12000
  seed: 4
  reward_scale: 1.0
  validation_fraction: 0.1
  log_every: 500
  checkpoint_every: 1200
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
  batch_size: 256
  discount: 0.99
  tau: 0.005
  actor_lr: 3.0e-05
  critic_lr: 0.0003
  entropy_lr: 3.0e-05
  automatic_entropy_tuning: true
  initial_entropy_alpha: 1.0
  target_entropy: null
  conservative_weight: 5.0
  n_actions: 10
  importance_sample: true
  cql_temperature: 1.0
  deterministic_backup: false
  lagrange: false
  lagrange_threshold: 10.0
  lagrange_lr: 0.0003
  critics: 2
  critic:
    hidden:
    - 256
    - 256
    - 256
    activation: relu
    layer_norm: false
  actor:
    hidden:
    - 256
    - 256
    - 256
    activation: relu
    layer_norm: false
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
reward_scale_applied: 1.0
