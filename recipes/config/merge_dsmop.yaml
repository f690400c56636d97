# DSMOP-Drive on the merge ramp (recipes/merge_dsmop.py), composed by Hydra from config groups: the
# run settings (run.yaml), env, reward, collector, model, constraint, logger and eval are the same
# files merge_baselines.yaml uses, and algo/<name>.yaml holds each algorithm's own sections.
#   algo=dsmop_no_jepa         picks another file of a group (here the w/o DC-JEPA ablation)
#   critic.lr=3e-4             overrides one value
#   --cfg job                  prints the composed config and exits
defaults:
  - run
  - env: merge_ramp
  - reward: utility
  - collector: default
  - model: default
  - constraint: default
  - logger: default
  - eval: default
  - algo: dsmop              # dsmop | dsmop_paper | dsmop_no_jepa | dsmop_no_dsrmopo
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

hydra:
  run:
    dir: .
  output_subdir: null
