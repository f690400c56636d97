# Issue 12's learning check of collector.envs_per_worker=auto for a baseline: SAC-Lag with today's
# defaults (auto: 8 episode slots of 256 steps per epoch on the trial's one worker), 3 seeds, 100
# epochs x 2048 frames, evaluated 400 x 3. Compare with recipes/grids/issue11_v1_e100.yaml's SAC-Lag
# row (the same config with one episode per worker). docs/results.md has the table.
name: issue12_auto_sac_lag_e100
table: 1
methods:
  SAC-Lag: {recipe: merge_baselines, overrides: [algo=sac_lag]}
seeds: [0, 1, 2]
overrides: [epochs=100, logger.backend=none, logger.video=false]
trial: {num_cpus: 1, collector_workers: 1}
