# HISTORICAL: ran on 2026-12-16/17 (commits 600f083-9cc00ce) under the defaults of that day, before commit 373d6c2: constraint.tolerance=0.05,
# algo/dsmop.yaml as it was then (one GAE lambda for every head, updater.reuse_batches=1), the baselines' success_end=terminal. Today's defaults give other trials (add the old values to rerun it as it ran).
# Superseded for Table I / II on v1 by recipes/grids/v1_tables.yaml (docs/protocol.md).
# Issue 11's comparison on dsmop/MergeRamp-v1 at the study budget: DSMOP-Drive (today's defaults:
# absorbing heads, d = 0.2), SAC-Lag and the two ablations, 3 seeds, 100 epochs x 2048 frames each,
# evaluated 400 x 3. The DSMOP-Drive trials are those of recipes/grids/issue11_e100.yaml's absorbing
# row (the same composed config; trial.json says imported_from). docs/notebook/v1.md has the table.
name: issue11_v1_e100
table: 1                     # Table I layout: the paper's value in brackets for DSMOP-Drive and SAC-Lag
methods:
  DSMOP-Drive: {recipe: merge_dsmop, overrides: [algo=dsmop]}
  SAC-Lag: {recipe: merge_baselines, overrides: [algo=sac_lag]}
  w/o DC-JEPA: {recipe: merge_dsmop, overrides: [algo=dsmop_no_jepa]}
  w/o DSR-MOPO: {recipe: merge_dsmop, overrides: [algo=dsmop_no_dsrmopo]}
seeds: [0, 1, 2]
overrides: [epochs=100, collector.envs_per_worker=1, logger.backend=none, logger.video=false]  # envs_per_worker: the default then
trial: {num_cpus: 1, collector_workers: 1}
