# @package _global_
# CRPO (primal constraint rectification): algo/npg.yaml's critic and trust region, plus a cost
# critic; each step improves the utility while the constraint holds, else descends the violated cost.
defaults:
  - npg
  - _self_
algo: crpo
