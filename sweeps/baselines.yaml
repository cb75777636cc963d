# Paper Tables 1-2: the seven methods x evaluation maps x densities x seeds (a grid).
# Every method trains on the same town03 dataset; `map` and `vehicles` set where the periodic
# evaluation drives (the final tables come from `didrive evaluate` / `didrive pipeline`).
name: baselines
metric: eval/return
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
grid:
  algo: [iql, cql, optidice, td3_bc, qgpo, diffusion_ql, didrive]
  map: [town03, town05]
  vehicles: [20, 40, 60]
  seed: [0, 1, 2]
sizes:
  smoke:
    data:
      collect: {map: town03, densities: [20], episodes: 6, shard_episodes: 3, max_steps: 40,
                seed: 0}
    train: {steps: 20, log_every: 10, eval_every: 20, eval_episodes: 1, eval_max_steps: 20}
    overrides:
      iql: {batch_size: 32}
      td3_bc: {batch_size: 32}
    grid: {algo: [iql, td3_bc], map: [town03], vehicles: [20], seed: [0]}
