# @package _global_
# NPG (TRPO on the scalar utility with a crash penalty): Table II's "Baseline (NPG)".
defaults:
  - /critic: value
  - _self_
algo: npg
trpo:                        # NaturalGradientUpdater, the trust region of algo/dsmop.yaml's updater
  max_kl: 0.01
  cg_iters: 10
  cg_damping: 0.1
  line_search_steps: 10
