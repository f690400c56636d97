# Issue 11's next lever over 3 seeds: the absorbing-heads default plus the windowed constraint
# estimate (J over the last 5 epochs, violated iff J - 1 SE > d + tol), 100 epochs, 400 x 3.
# Compare with recipes/grids/issue11_e100.yaml's absorbing row (docs/results.md).
name: issue11_e100_window
table: null
methods:
  DSMOP-Drive (absorbing, window 5, z 1): {recipe: merge_dsmop, overrides: [algo=dsmop, constraint.window=5, constraint.z=1.0]}
seeds: [0, 1, 2]
overrides: [epochs=100, collector.envs_per_worker=1, logger.backend=none, logger.video=false]  # envs_per_worker: the default then
trial: {num_cpus: 1, collector_workers: 1}
