# @package _global_
# PPO-Lagrangian: algo/ppo.yaml plus a cost critic and the multiplier of lagrangian/default.yaml.
defaults:
  - ppo
  - /lagrangian: default
  - _self_
algo: ppo_lag
