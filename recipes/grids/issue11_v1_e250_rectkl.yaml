# HISTORICAL: ran on 2026-12-17 (its trials; commit 05cf0b7 reruns them) under the defaults of that day, before commit 373d6c2: constraint.tolerance=0.05,
# algo/dsmop.yaml as it was then (one GAE lambda for every head, updater.reuse_batches=1). Today's defaults give other trials (add the old values to rerun it as it ran).
# Superseded for Table I / II on v1 by recipes/grids/v1_tables.yaml (docs/protocol.md).
# Issue 11's rectify_max_kl lever at the default budget: DSMOP-Drive with updater.rectify_max_kl=0.1
# (Eq. 10's step under a KL bound of 0.1; NCR-PG's stays at max_kl = 0.01), 250 epochs, 3 seeds, 8
# episodes per worker as in recipes/grids/issue11_v1_e250.yaml, its comparison (the same config with
# rectify_max_kl null). The three runs ran as single runs (outputs/v1/dsmop_e250_envs8_rectkl0.1/seed*)
# and are imported (trial.json imported_from). docs/notebook/v1.md has the table. updater.rectify_max_kl has
# left the code (issue 38): this grid runs with commit 05cf0b7.
name: issue11_v1_e250_rectkl
table: 1
methods:
  DSMOP-Drive, rectify_max_kl 0.1: {recipe: merge_dsmop, overrides: [algo=dsmop, collector.envs_per_worker=8, updater.rectify_max_kl=0.1]}
seeds: [0, 1, 2]
overrides: [epochs=250, logger.backend=none, logger.video=false]
trial: {num_cpus: 1, collector_workers: 1}
