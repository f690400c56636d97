# HISTORICAL: ran on 2026-12-17 (commit 9cc00ce) under the defaults of that day, before commit 373d6c2: constraint.tolerance=0.05,
# the baselines' success_end=terminal. Today's defaults give other trials (add the old values to rerun it as it ran).
# Superseded for Table I / II on v1 by recipes/grids/v1_tables.yaml (docs/protocol.md).
# Issue 12's learning check of collector.envs_per_worker=auto for a baseline: SAC-Lag with today's
# defaults (auto: 8 episode slots of 256 steps per epoch on the trial's one worker), 3 seeds, 100
# epochs x 2048 frames, evaluated 400 x 3. Compare with recipes/grids/issue11_v1_e100.yaml's SAC-Lag
# row (the same config with one episode per worker). docs/notebook/v1.md has the table.
name: issue12_auto_sac_lag_e100
table: 1
methods:
  SAC-Lag: {recipe: merge_baselines, overrides: [algo=sac_lag]}
seeds: [0, 1, 2]
overrides: [epochs=100, logger.backend=none, logger.video=false]
trial: {num_cpus: 1, collector_workers: 1}
