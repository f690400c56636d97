# HISTORICAL: ran on 2026-12-16/17 (commits ac74aef-9cc00ce) under the defaults of that day, before commit 373d6c2: constraint.tolerance=0.05,
# algo/dsmop.yaml as it was then (one GAE lambda for every head, updater.reuse_batches=1). Today's defaults give other trials (add the old values to rerun it as it ran).
# Superseded for Table I / II on v1 by recipes/grids/v1_tables.yaml (docs/protocol.md).
# Issue 11's next lever over 3 seeds: the absorbing-heads default plus the windowed constraint
# estimate (J over the last 5 epochs, violated iff J - 1 SE > d + tol), 100 epochs, 400 x 3.
# Compare with recipes/grids/issue11_e100.yaml's absorbing row (docs/notebook/v1.md).
name: issue11_e100_window
table: null
methods:
  DSMOP-Drive (absorbing, window 5, z 1): {recipe: merge_dsmop, overrides: [algo=dsmop, constraint.window=5, constraint.z=1.0]}
seeds: [0, 1, 2]
overrides: [epochs=100, collector.envs_per_worker=1, logger.backend=none, logger.video=false]  # envs_per_worker: the default then
trial: {num_cpus: 1, collector_workers: 1}
