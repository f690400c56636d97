# @package _global_
# SAC-Lagrangian: algo/sac.yaml plus cost Q critics and the multiplier of lagrangian/default.yaml.
defaults:
  - sac
  - /lagrangian: default
  - _self_
algo: sac_lag
