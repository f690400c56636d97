# Table II of the paper (ablations) on dsmop/MergeRamp-v1: the full method, w/o DC-JEPA, w/o DSR-MOPO
# and the NPG baseline, 3 training seeds, the default budget, the 400 x 3 evaluation.
name: table2
table: 2
methods:
  Full: {recipe: merge_dsmop, overrides: [algo=dsmop]}
  w/o DC-JEPA: {recipe: merge_dsmop, overrides: [algo=dsmop_no_jepa]}
  w/o DSR-MOPO: {recipe: merge_dsmop, overrides: [algo=dsmop_no_dsrmopo]}
  NPG: {recipe: merge_baselines, overrides: [algo=npg]}
seeds: [0, 1, 2]
overrides: [logger.video=false]
trial: {num_cpus: 1, collector_workers: 1}
