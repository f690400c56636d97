# HISTORICAL: ran on 2026-12-17 (commits 9cd1d97-7a6bb31) under the defaults of that day, before commit 373d6c2: constraint.tolerance=0.05,
# algo/dsmop.yaml as it was then (one GAE lambda for every head, updater.reuse_batches=1). Today's defaults give other trials (add the old values to rerun it as it ran).
# Superseded for Table I / II on v1 by recipes/grids/v1_tables.yaml (docs/protocol.md).
# Issue 11 at the default budget: DSMOP-Drive with today's defaults (250 epochs x 2048 frames, the
# paper's budget), seeds 0, 1, 2, evaluated 400 x 3, collected with 8 episodes per worker (issue 12's
# batched env; outputs/v1/dsmop_e250/seed0 is the same seed with the default 1, the learning check).
# Seed 0 is the single run of the same config, outputs/v1/dsmop_e250_envs8/seed0, imported
# (trial.json `imported_from`).  docs/notebook/v1.md has the table.
name: issue11_v1_e250
table: 1
methods:
  DSMOP-Drive: {recipe: merge_dsmop, overrides: [algo=dsmop, collector.envs_per_worker=8]}
seeds: [0, 1, 2]
overrides: [epochs=250, logger.backend=none, logger.video=false]
trial: {num_cpus: 1, collector_workers: 1}
