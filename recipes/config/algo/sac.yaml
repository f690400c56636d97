# @package _global_
# SAC (recipes/merge_baselines.py): DiscreteSACLoss on the one-hot meta-actions (SACLoss for a
# continuous action space), with an explicit crash penalty (reward.crash_penalty=auto).
algo: sac
sac:
  lr: 1.0e-3                 # [paper]; actor, Q critics, entropy coefficient and cost critic
  gamma: 0.99
  batch_size: 256
  buffer_size: 100000        # ~50 epochs of frames
  utd_ratio: 0.25            # gradient steps per collected frame: 512 per epoch
  tau: 0.005                 # SoftUpdate of the target Q networks
  num_qvalue_nets: 2
  alpha_init: 0.2
  target_entropy_weight: 0.5 # discrete: target entropy 0.5 log(n); TorchRL's 0.98 keeps the policy ~uniform
  max_grad_norm: 10.0
  warmup_frames: 0           # gradient steps start once the buffer holds this many frames (and one batch)
