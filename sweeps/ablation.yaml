# Paper Table 3: DiDrive ablation rows A-E x densities x seeds (a grid).
# Rows (platform/ablation.py): A = no 3DICE; B = 3DICE only; C = + RGSE; D = + CMCM; E = full.
# Ranked on the scenario suite's pass rate (5 instances per cell at each evaluation; the
# random episodes at each grid density stay logged as eval/*).
name: ablation
metric: suite/pass_rate
mode: max
algo: didrive
data:
  collect: {map: town03, densities: [20, 40, 60], episodes: 7200, shard_episodes: 50,
            max_steps: 175, seed: 0}
train:
  steps: 200000
  log_every: 1000
  eval_every: 20000
  eval_episodes: 5
  eval_max_steps: 1000
  eval_suite: safety-v2
  eval_suite_instances: 5
overrides:
  didrive: {selection: mean}   # the paper's candidate selection in every row of Table 3
grid:
  row: [A, B, C, D, E]
  vehicles: [20, 40, 60]
  seed: [0, 1, 2]
sizes:
  smoke:
    data:
      collect: {map: town03, densities: [20], episodes: 6, shard_episodes: 3, max_steps: 40,
                seed: 0}
    train: {steps: 20, log_every: 10, eval_every: 20, eval_episodes: 1, eval_max_steps: 20,
            eval_suite_instances: 1}
    overrides:
      didrive: {batch_size: 32, pretrain_steps: 10, critics: 4, candidates: 8}
    grid: {row: [A, E], vehicles: [20], seed: [0]}
