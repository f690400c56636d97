# @package _global_
# PPO (recipes/merge_baselines.py): TorchRL ClipPPOLoss on the utility, with an explicit crash
# penalty (reward.crash_penalty=auto), V critic of critic/value.yaml.
defaults:
  - /critic: value
  - _self_
algo: ppo
ppo:
  lr: 3.0e-4                 # the usual PPO step size (1e-3 with 10 epochs of minibatches overshoots)
  epochs: 10
  minibatch: 256
  clip_epsilon: 0.2
  entropy_coeff: 0.01
  normalize_advantage: true
  max_grad_norm: 0.5
