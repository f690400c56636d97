# Table I of the paper on the default scenario (dsmop/MergeRamp-v1): the six methods, 3 training
# seeds, the default budget (250 epochs x 2048 frames) and the 400 x 3 evaluation of each seed.
# 18 runs of 30-75 min each on one core: a cluster's job (docs/distributed.md).
name: table1
table: 1
methods:
  PPO: {recipe: merge_baselines, overrides: [algo=ppo]}
  SAC: {recipe: merge_baselines, overrides: [algo=sac]}
  PPO-Lag: {recipe: merge_baselines, overrides: [algo=ppo_lag]}
  SAC-Lag: {recipe: merge_baselines, overrides: [algo=sac_lag]}
  CRPO: {recipe: merge_baselines, overrides: [algo=crpo]}
  DSMOP-Drive: {recipe: merge_dsmop, overrides: [algo=dsmop]}
seeds: [0, 1, 2]
overrides: [logger.video=false]
trial: {num_cpus: 1, collector_workers: 1}
