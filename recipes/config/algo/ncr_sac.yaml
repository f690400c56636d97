# @package _global_
# NCR-SAC (recipes/merge_baselines.py; dsmop_torchrl.train.baselines.ncr_sac): DSMOP-Drive's policy
# step, NCR-PG (Eq. 6-9) and constraint rectification (Eq. 10), on discrete SAC's off-policy critic.
# A deviation from the paper (docs/method_map.md, "NCR-SAC"): the heads are soft Q critics learned
# from a replay buffer, and the actor takes utd_ratio x frames Adam steps per epoch along the NCR-PG
# direction of the heads' gradients (the check's constraint holds) or the cost's descent (violated).
# The objectives' weights are reward.xi; the constraint is constraint/default.yaml's.
defaults:
  - sac
  - _self_
algo: ncr_sac
ncr:
  # what the objective heads learn: DSMOP-Drive's critic.head_rewards (absorbing: a success continues
  # at the best per-step reward to the horizon, a crash at the worst; docs/method_map.md, "Episode ends")
  head_rewards: absorbing
  psi2: 0.1                  # the pull towards the consensus gradient (DSMOP-Drive's updater.psi2); psi1 = 0
