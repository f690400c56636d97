# HISTORICAL: ran on 2026-12-25 (commit be48456) under the defaults of that day, before commit 373d6c2: constraint.tolerance=0.05,
# SAC-Lag's success_end as overridden below. Today's defaults give other trials (add the old values to rerun it as it ran).
# Superseded for Table I / II on v1 by recipes/grids/v1_tables.yaml (docs/protocol.md).
# Issue 11: NCR-SAC (DSMOP-Drive's NCR-PG direction and rectification on SAC's off-policy critic; a
# deviation, docs/method_map.md) beside SAC-Lag with the same episode end (success_end=absorbing, as
# NCR-SAC's absorbing heads), 3 seeds, 100 epochs x 2048 frames, evaluated 400 x 3, one CPU a trial.
# docs/notebook/v1.md, "NCR-SAC", has the table of the runs made outside the grid with the same configs.
name: issue11_ncr_sac_e100
table: 1
methods:
  NCR-SAC: {recipe: merge_baselines, overrides: [algo=ncr_sac]}
  SAC-Lag: {recipe: merge_baselines, overrides: [algo=sac_lag, success_end=absorbing]}
seeds: [0, 1, 2]
overrides: [epochs=100, logger.backend=none, logger.video=false]
trial: {num_cpus: 1, collector_workers: 1}
