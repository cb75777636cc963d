train:
  algo: iql
  data: /work/runs/study/seed2/dataset
  out: /work/runs/study/seed2/train/iql
  steps: 12000
  seed: 2
  reward_scale: return_range
  validation_fraction: 0.1
  log_every: 500
  checkpoint_every: 1200
  keep_checkpoints: 2
  threads: 1
  precision: float32
  compile: false
  device: cpu
  progress: false
  eval_every: 2000
  eval_episodes: 3
  eval_map: town03
  eval_vehicles: 40
  eval_max_steps: 200
  eval_seed: 0
  existing: overwrite
algorithm:
  batch_size: 256
  discount: 0.99
  expectile: 0.7
  temperature: 3.0
  max_weight: 100.0
  tau: 0.005
  actor_lr: 0.0003
  critic_lr: 0.0003
  value_lr: 0.0003
  actor_lr_cosine_steps: 1000000
  critics: 2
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
    layer_norm: false
  actor:
    hidden:
    - 256
    - 256
    activation: relu
    layer_norm: false
git_revision: b6cbca0333f4387e23bbe37f2409103de161f08d
dataset_fingerprint: 882c3de2b5348eb6
package_versions:
  didrive: 0.1.0
  numpy: 2.4.6
  torch: 2.13.0+cpu
  gymnasium: 1.4.0
  highway-env: 1.12.1
  h5py: 3.16.0
  ray: 2.61.0
reward_scale_applied: 0.21209360376764883
