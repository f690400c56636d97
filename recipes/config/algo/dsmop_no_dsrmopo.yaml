# @package _global_
# Ablation w/o DSR-MOPO (Table II): the same critic and DC-JEPA as algo/dsmop.yaml, then a
# linear-scalarized advantage sum xi_i A_i - w A_cost (w: updater.scalarized_cost_weight) and a plain
# natural-gradient step (NaturalGradientUpdater), no NCR-PG, no rectification.
defaults:
  - dsmop
  - _self_
algo: dsmop_no_dsrmopo
