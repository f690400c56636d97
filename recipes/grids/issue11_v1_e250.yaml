# Issue 11 at the default budget: DSMOP-Drive with today's defaults (250 epochs x 2048 frames, the
# paper's budget), seeds 0, 1, 2, evaluated 400 x 3.  Seed 0 is the single run of the same config,
# outputs/v1/dsmop_e250/seed0, imported (trial.json `imported_from`).  Compare with the 100-epoch
# study, recipes/grids/issue11_v1_e100.yaml (docs/results.md).
name: issue11_v1_e250
table: 1
methods:
  DSMOP-Drive: {recipe: merge_dsmop, overrides: [algo=dsmop]}
seeds: [0, 1, 2]
overrides: [epochs=250, logger.backend=none, logger.video=false]
trial: {num_cpus: 1, collector_workers: 1}
