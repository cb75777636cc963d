# 3DICE hyperparameters (paper: eta, c_clip, lambda_v, lambda_var, lambda_mean, alpha; ours: the
# guidance scale and the candidate selection rule): Optuna search with ASHA early stopping on
# the scenario suite's pass rate at each periodic evaluation (5 instances of each of its 4
# cells: a binomial SE of at most 11 points, where 5 random episodes' return has an SD of about
# 1,450 and ranks noise; docs/notes/evaluation-power.md). Random episodes stay logged (eval/*).
name: 3dice
metric: suite/pass_rate
mode: max
algo: didrive
data:
  collect: {map: town03, densities: [20, 40, 60], episodes: 7200, shard_episodes: 50,
            max_steps: 175, seed: 0}
train:
  steps: 200000
  log_every: 1000
  eval_every: 10000
  eval_episodes: 5
  eval_max_steps: 1000
  eval_suite: safety-v2
  eval_suite_instances: 5
search:
  eta: {uniform: [0.9, 0.999]}
  c_clip: {loguniform: [1.0, 100.0]}
  lambda_v: {loguniform: [1.0e-5, 1.0e-1]}
  lambda_var: {loguniform: [1.0e-5, 1.0e-1]}
  lambda_mean: {loguniform: [1.0e-5, 1.0e-1]}
  alpha: {loguniform: [0.005, 0.5]}       # a share of mean |Q| (dice_units: relative)
  guidance_scale: {uniform: [0.5, 4.0]}   # Diffusion-DICE tunes 1-4 per task
  selection: {choice: [mean, lcb, first]}
num_samples: 40
searcher: optuna
scheduler:
  asha: {max_t: 20, grace_period: 3, reduction_factor: 2}
sizes:
  smoke:
    data:
      collect: {map: town03, densities: [20], episodes: 6, shard_episodes: 3, max_steps: 40,
                seed: 0}
    # the smoke ranks on the episodes' return (the suite's path is the ablation smoke's)
    metric: eval/return
    train: {steps: 40, log_every: 10, eval_every: 10, eval_episodes: 1, eval_max_steps: 15,
            eval_suite: null}
    overrides:
      didrive: {batch_size: 32, pretrain_steps: 10, critics: 4, candidates: 8}
    num_samples: 3
    scheduler:
      asha: {max_t: 4, grace_period: 1, reduction_factor: 2}
