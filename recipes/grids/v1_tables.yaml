# Table I and II on dsmop/MergeRamp-v1 as one pre-registered, matched result (docs/protocol.md has the
# rules; this file is their machine-readable half). Every trial: the default budget (250 epochs x 2048
# frames), the default config (absorbing success end for the baselines, one limit d = 0.2 with no
# tolerance for every constrained method), one collector worker and one thread, the 400 x 3 evaluation.
# The training seeds 100-104 took no part in choosing any default (those were chosen on seeds 0-2).
# Methods are listed in the order they run. It ships into reference/v1/table (finished trials only):
#
#     python recipes/grid.py recipes/grids/v1_tables.yaml --out reference/v1/table --num-cpus 2
#     python recipes/grid.py recipes/grids/v1_tables.yaml --out reference/v1/table --summary-only
name: v1_tables
table: null
methods:
  # DSMOP-Drive: today's default (algo/dsmop.yaml) and the paper's configuration (every deviation off)
  DSMOP-Drive: {recipe: merge_dsmop, overrides: [algo=dsmop], seeds: [100, 101, 102, 103, 104]}
  DSMOP-Drive (paper): {recipe: merge_dsmop, overrides: [algo=dsmop_paper], seeds: [100, 101, 102, 103, 104]}
  # Table II's ablations, each the default with one module removed
  w/o DC-JEPA: {recipe: merge_dsmop, overrides: [algo=dsmop_no_jepa], seeds: [100, 101, 102]}
  w/o DSR-MOPO: {recipe: merge_dsmop, overrides: [algo=dsmop_no_dsrmopo], seeds: [100, 101, 102]}
  # the default with one of its three deviations from the paper turned off (the confirmation runs)
  DSMOP-Drive, raw heads: {recipe: merge_dsmop, overrides: [algo=dsmop, critic.head_rewards=raw,
                                                          "critic.reward_scale=[0.0333,0.1,1.0,1.0]"],
                           seeds: [100, 101, 102, 103, 104]}
  DSMOP-Drive, one GAE lambda: {recipe: merge_dsmop, overrides: [algo=dsmop, critic.cost_lmbda=null],
                                seeds: [100, 101, 102, 103, 104]}
  DSMOP-Drive, this batch only: {recipe: merge_dsmop, overrides: [algo=dsmop, updater.reuse_batches=1],
                                 seeds: [100, 101, 102, 103, 104]}
  # the labelled variant, then the paper's baselines (after issue 44's reference check; docs/protocol.md)
  NCR-SAC: {recipe: merge_baselines, overrides: [algo=ncr_sac], seeds: [100, 101, 102, 103, 104]}
  SAC-Lag: {recipe: merge_baselines, overrides: [algo=sac_lag], seeds: [100, 101, 102, 103, 104]}
  PPO-Lag: {recipe: merge_baselines, overrides: [algo=ppo_lag]}
  CRPO: {recipe: merge_baselines, overrides: [algo=crpo]}
  PPO: {recipe: merge_baselines, overrides: [algo=ppo]}
  SAC: {recipe: merge_baselines, overrides: [algo=sac]}
  NPG: {recipe: merge_baselines, overrides: [algo=npg]}
seeds: [100, 101, 102]
overrides: [logger.backend=none, logger.video=false]
trial: {num_cpus: 1, collector_workers: 1}
tables:
  Table I: [PPO, SAC, PPO-Lag, SAC-Lag, CRPO, DSMOP-Drive (paper), DSMOP-Drive, NCR-SAC]
  Table II: [DSMOP-Drive, w/o DC-JEPA, w/o DSR-MOPO, NPG]
  Deviations: [DSMOP-Drive, DSMOP-Drive (paper), "DSMOP-Drive, raw heads", "DSMOP-Drive, one GAE lambda",
               "DSMOP-Drive, this batch only"]
# each pair is decided by docs/protocol.md's rule (high-density success; a = the row under test)
comparisons:
  - {a: DSMOP-Drive, b: DSMOP-Drive (paper)}
  - {a: DSMOP-Drive, b: "DSMOP-Drive, raw heads"}
  - {a: DSMOP-Drive, b: "DSMOP-Drive, one GAE lambda"}
  - {a: DSMOP-Drive, b: "DSMOP-Drive, this batch only"}
  - {a: DSMOP-Drive, b: w/o DC-JEPA}
  - {a: DSMOP-Drive, b: w/o DSR-MOPO}
  - {a: DSMOP-Drive, b: NPG}
  - {a: DSMOP-Drive (paper), b: NPG}
  - {a: DSMOP-Drive, b: NCR-SAC}
  - {a: DSMOP-Drive, b: SAC-Lag}
  - {a: DSMOP-Drive, b: PPO-Lag}
  - {a: DSMOP-Drive, b: CRPO}
  - {a: DSMOP-Drive, b: PPO}
  - {a: DSMOP-Drive, b: SAC}
  - {a: NCR-SAC, b: SAC-Lag}
