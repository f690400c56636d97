# DSMOP-Drive on the merge ramp (recipes/merge_dsmop.py).  Values the paper gives are marked
# [paper]; the others are this project's choices, with the reason beside them.
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

# dsmop | dsmop_no_jepa (w/o DC-JEPA: lambda_JEPA = 0) | dsmop_no_dsrmopo (w/o DSR-MOPO: same critic
# and JEPA, a linear-scalarized advantage with a cost penalty, a plain natural-gradient step)
algo: dsmop
seed: 0                      # training seeds must stay below 1e6 (evaluation seeds start at 1e9)
output_dir: outputs/${algo}/seed${seed}   # gitignored; a directory holding a run is refused (see overwrite)
resume: null                 # a run directory (or its checkpoint.pt) to continue, in that directory
overwrite: false             # true: replace the run already in output_dir
epochs: 250                  # [paper]
device: cpu

env:
  id: dsmop/MergeRamp-v1     # the calibrated scenario (docs/environment.md); dsmop/MergeRamp-v0: the first one
  density: medium            # training density level (low | medium | high); medium spans 0.5-0.9
  config: {}                 # MergeRampEnv overrides (validated against MergeRampEnv.default_config);
                             # its default fast_simulation=true gives stock-identical trajectories
reward:                      # MultiObjectiveReward
  w_steer: 0.5               # Eq. 13 steering weight: steering is rarer than acceleration, half weight
  lambda_c: 1.0              # Eq. 14: a prohibited action costs as much as one crash indicator
  xi: [1.0, 1.0, 1.0]        # equal weights of (eff, flow, comf) in the utility and in NCR-PG
  v_max: 30.0                # utility: progress at the road's top speed -> 1
  flow_scale: 10.0           # utility: a 10 m/s mismatch with the neighbours -> 0
  crash_penalty: 0.0         # DSMOP sees crashes through the cost only

collector:
  workers: auto              # one worker process per core
  frames_per_epoch: 2048     # ~30 episodes per epoch; 250 epochs = 512k frames, fits a 2-core machine

model:
  actor_hidden: [64, 64]
  critic_hidden: [256, 256]
  latent_dim: 128
  head_hidden: [64]
  action_embed: 32
  predictor_hidden: [256]

critic:                      # policy evaluation (Eq. 1-2) + DC-JEPA (Eq. 15-18)
  lr: 1.0e-3                 # [paper]
  k_v: 10                    # K_v passes over the batch per epoch
  minibatch: 256
  gamma: 0.99
  lmbda: 0.95
  target_keep: 0.8           # lagged target: phi_targ <- 0.8 phi_targ + 0.2 phi after each pass
  reward_scale: [0.0333, 0.1, 1.0, 1.0]   # eff / 30 m/s, flow / 10 m/s: heads on comparable scales
  # raw: the heads learn Eq. 11-13 as they are.  normalized: they learn the [0, 1] normalized
  # objectives of the utility instead (docs/environment.md); r_flow and r_comf are <= 0 per step,
  # so raw heads value an early end of the episode (a crash) -- see docs/results.md, run C -- and
  # normalized ones (>= 0) value dawdling.  absorbing: normalized, and a terminal step continues to
  # the horizon at the best per-step reward (1) after a success, the worst (0) after a crash or
  # off-road end: no head prefers a crash to a success (docs/method_map.md, "Episode ends").
  # normalized and absorbing want reward_scale [1, 1, 1, 1].  raw stays the default until the study.
  head_rewards: raw
  max_grad_norm: 1.0
jepa:
  coef: 1.0                  # lambda_JEPA of Eq. 18
  tau: 0.99                  # Eq. 16 EMA of the target encoder, per minibatch step

updater:                     # NCR-PG (Eq. 3-9) and constraint rectification (Eq. 10)
  max_kl: 0.01               # eps0 of Eq. 3 (TRPO's usual bound)
  psi1: 1.0
  psi2: 0.1                  # pull towards the consensus gradient v0
  cg_iters: 10
  cg_damping: 0.1
  fisher: score              # Eq. 5
  line_search_steps: 10
  # beta: + beta * grad H (mean policy entropy on the batch) in every objective of both branches,
  # NCR-PG (Eq. 6-9) and rectification (Eq. 10).  0: the paper, no entropy term (a deviation when
  # > 0, docs/method_map.md); the shipped run ended at 0.17-0.30 nats of max 1.61.  NCR-PG only:
  # dsmop_no_dsrmopo's plain natural-gradient step has no entropy term and refuses > 0.
  entropy_coef: 0.0
  scalarized_cost_weight: 1.0  # only for dsmop_no_dsrmopo: A = sum xi_i A_i - w A_cost

constraint:
  # expected episodic C_total d.  An ego crash costs 2 (the ego's and the other vehicle's indicator),
  # so d = 0.2 allows at most ~10% crashed episodes; a first run with d = 0.5 settled at a ~30%
  # crash ratio on the constraint boundary (docs/results.md).
  cost_limit: 0.2
  tolerance: 0.05
  # J over the episodes of the last `window` epochs, with its standard error SE; violated iff
  # J - z * SE > cost_limit + tolerance (docs/environment.md, "The constraint check").  1 and 0: the
  # single-batch point estimate of the shipped runs and of the baselines (whose check has no window);
  # one batch's SE is ~0.18, the size of the limit.  The values for the main run: issue 11's study.
  window: 1
  z: 0.0

logger:
  backend: wandb             # wandb | csv | tensorboard | none
  wandb_mode: offline        # offline: `wandb sync <output_dir>/wandb/offline-run-*` later
  project: dsmop-torchrl
  video: true                # a GIF of one evaluation episode at the end

checkpoint:
  every: 10                  # epochs

eval:
  episodes: 400              # [paper] per density level
  levels: [low, medium, high]
  workers: auto
  run: true                  # evaluate the final policy at the end of training

progress: true
hydra:
  run:
    dir: .
  output_subdir: null
