# @package _global_
# DSMOP-Drive in the paper's own configuration: algo/dsmop.yaml with the paper's choice wherever that
# file departs from it (docs/method_map.md): the heads learn Eq. 11-13 as they are, one GAE lambda for
# every head, and the policy step learns from this epoch's batch only.
defaults:
  - dsmop
  - _self_
algo: dsmop_paper
critic:
  head_rewards: raw
  reward_scale: [0.0333, 0.1, 1.0, 1.0]   # raw r_eff is ~25 per step and would dominate the summed MSE
  cost_lmbda: null
updater:
  reuse_batches: 1
