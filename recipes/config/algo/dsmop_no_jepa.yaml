# @package _global_
# Ablation w/o DC-JEPA (Table II): DSMOP-Drive with lambda_JEPA = 0, everything else as algo/dsmop.yaml.
defaults:
  - dsmop
  - _self_
algo: dsmop_no_jepa
jepa:
  coef: 0.0                  # what "w/o DC-JEPA" means; another value is refused
