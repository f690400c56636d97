# The paper's baselines on the merge ramp (recipes/merge_baselines.py), composed from the same
# shared groups as merge_dsmop.yaml (same env, utility, constraint, budget, collectors, logging,
# checkpoints and evaluation); algo/<name>.yaml holds each algorithm's own sections.
#   algo=sac_lag               picks the algorithm
#   sac.lr=3e-4                overrides one value of its sections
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
  - algo: ppo                # ppo | sac | ppo_lag | sac_lag | crpo | npg
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

# How a success ends the utility's return that the baselines learn. terminal: it ends it (the paper's
# baselines). absorbing: it continues at the utility's best value (1) to the time limit, so that a
# quick merge is worth more than staying on the road (dsmop_torchrl.train.baselines.common).
success_end: absorbing       # terminal | absorbing (absorbing: the same episode end as DSMOP-Drive's heads; docs/protocol.md)

hydra:
  run:
    dir: .
  output_subdir: null
