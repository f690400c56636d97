# HISTORICAL: ran on 2026-12-16/17 (commits 3a76c07-9cc00ce) under the defaults of that day, before commit 373d6c2: constraint.tolerance=0.05,
# algo/dsmop.yaml as it was then (one GAE lambda for every head, updater.reuse_batches=1). Today's defaults give other trials (add the old values to rerun it as it ran).
# Superseded for Table I / II on v1 by recipes/grids/v1_tables.yaml (docs/protocol.md).
# Issue 11's lever study over 3 seeds: DSMOP-Drive as configured vs with absorbing head rewards
# (critic.head_rewards=absorbing, the single lever that helped most on seed 0), 100 epochs each,
# evaluated 400 x 3. docs/notebook/v1.md, "DSMOP-Drive on v1", has the table this grid wrote.
name: issue11_e100
table: null
methods:
  DSMOP-Drive (heads raw): {recipe: merge_dsmop, overrides: [algo=dsmop]}
  DSMOP-Drive (heads absorbing): {recipe: merge_dsmop, overrides: [algo=dsmop, critic.head_rewards=absorbing,
                                                                   "critic.reward_scale=[1.0,1.0,1.0,1.0]"]}
seeds: [0, 1, 2]
overrides: [epochs=100, collector.envs_per_worker=1, logger.backend=none, logger.video=false]  # envs_per_worker: the default then
trial: {num_cpus: 1, collector_workers: 1}
