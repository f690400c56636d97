# The paper's baselines on the merge ramp (recipes/merge_baselines.py).  Same env, transform, frames
# per epoch, epochs, collectors, logging, checkpoints and evaluation as merge_dsmop.yaml; values the
# paper gives are marked [paper], the others are this project's choices, with the reason beside them.
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

# ppo | sac (unconstrained, explicit crash penalty) | ppo_lag | sac_lag (Lagrangian) | crpo (primal)
# | npg (TRPO on the scalar utility: Table II's "Baseline (NPG)")
algo: ppo
seed: 0                      # training seeds must stay below 1000 (evaluation seeds start at 1e9)
output_dir: outputs/${algo}/seed${seed}   # gitignored; a directory holding a run is refused (see overwrite)
resume: null                 # a run directory (or its checkpoint.pt) to continue, in that directory
overwrite: false             # true: replace the run already in output_dir
epochs: 250                  # [paper]
device: cpu

env:
  id: dsmop/MergeRamp-v1     # the calibrated scenario (docs/environment.md); dsmop/MergeRamp-v0: the first one
  density: medium            # training density level (low | medium | high), as merge_dsmop.yaml
  config:
    fast_simulation: true
reward:                      # MultiObjectiveReward; the utility settings are merge_dsmop.yaml's
  w_steer: 0.5
  lambda_c: 1.0
  xi: [1.0, 1.0, 1.0]
  v_max: 30.0
  flow_scale: 10.0
  # subtracted from the utility on an ego crash. auto: 1.0 for ppo, sac and npg (which see no cost
  # and would otherwise learn nothing from a crash but the lost future utility), 0.0 for ppo_lag,
  # sac_lag and crpo (they see crashes through the cost, like DSMOP). Logged train/avg_step_reward
  # is always the penalty-free utility (train/avg_step_reward_penalized: what the agent optimised).
  crash_penalty: auto

collector:
  workers: auto
  frames_per_epoch: 2048     # as merge_dsmop.yaml

model:
  actor_hidden: [64, 64]     # the actor of merge_dsmop.yaml (same builder, same checkpoint format)
  critic_hidden: [256, 256]  # V critics: encoder of make_value_module; SAC Q networks: MLP widths
  latent_dim: 128
  head_hidden: [64]

critic:                      # V critics of ppo, ppo_lag, npg, crpo: GAE + MSE regression after the policy step
  lr: 1.0e-3                 # [paper]
  gamma: 0.99
  lmbda: 0.95
  epochs: 10                 # passes over the batch (merge_dsmop's K_v)
  minibatch: 256
  max_grad_norm: 1.0

ppo:                         # ppo, ppo_lag: TorchRL ClipPPOLoss
  lr: 3.0e-4                 # the usual PPO step size (1e-3 with 10 epochs of minibatches overshoots)
  epochs: 10
  minibatch: 256
  clip_epsilon: 0.2
  entropy_coeff: 0.01
  normalize_advantage: true
  max_grad_norm: 0.5

trpo:                        # npg, crpo: NaturalGradientUpdater, as merge_dsmop.yaml's updater
  max_kl: 0.01
  cg_iters: 10
  cg_damping: 0.1
  fisher: score
  line_search_steps: 10

sac:                         # sac, sac_lag: DiscreteSACLoss (one-hot meta-actions) / SACLoss (continuous)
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

lagrangian:                  # ppo_lag, sac_lag: LagrangeMultiplier, updated once per epoch before the policy update
  method: gradient           # gradient (dual ascent with its own optimizer) | pid (PID Lagrangian, Stooke et al. 2020)
  init: 0.0
  optimizer: adam            # adam (OmniSafe: ~lr per update, with momentum) | sgd (lambda += lr (J - d))
  lr: 0.035                  # OmniSafe's lambda_lr
  betas: [0.9, 0.999]
  parameterization: projection   # projection (max(0, .)) | softplus
  upper_bound: null
  kp: 0.1
  ki: 0.01
  kd: 0.01
  pid_ema: 0.95
  d_delay: 10

constraint:                  # as merge_dsmop.yaml (tests/test_recipe.py checks they agree)
  cost_limit: 0.2            # expected episodic C_total d (ppo_lag, sac_lag, crpo; logged for all)
  tolerance: 0.05            # crpo: a constraint counts as violated beyond d + tolerance

logger:
  backend: wandb
  wandb_mode: offline
  project: dsmop-torchrl
  video: true

checkpoint:
  every: 10

eval:
  episodes: 400              # [paper]
  levels: [low, medium, high]
  workers: auto
  run: true

progress: true
hydra:
  run:
    dir: .
  output_subdir: null
