# @package _global_
# DSMOP-Drive (recipes/merge_dsmop.py): its sections beside the shared ones.  [paper] marks a value the
# paper gives; it gives no other.  Where this configuration departs from the paper, algo/dsmop_paper.yaml
# has the paper's choice (docs/method_map.md lists the deviations).
algo: dsmop

model:
  action_embed: 32           # width of DC-JEPA's action encoder
  predictor_hidden: [256]    # hidden widths of DC-JEPA's latent predictor

critic:                      # policy evaluation (Eq. 1-2) + DC-JEPA (Eq. 15-18)
  lr: 1.0e-3                 # Adam step of the critic and DC-JEPA [paper]
  k_v: 10                    # K_v: passes over the batch per epoch
  minibatch: 256
  gamma: 0.99
  lmbda: 0.95                # GAE lambda of the objective heads
  cost_lmbda: 0.2            # GAE lambda of the cost head(s); null: lmbda (the paper has one GAE)
  target_keep: 0.8           # lagged target critic: phi_targ <- 0.8 phi_targ + 0.2 phi after each pass
  # what the objective heads learn.  absorbing: the utility's [0, 1] normalized objectives, and a
  # terminal step continues to the horizon at the best per-step reward (1) after a success, the worst (0)
  # after a crash or off-road end, so no head prefers a crash to a success (docs/method_map.md, "Episode
  # ends").  raw: Eq. 11-13 as they are (the paper; use reward_scale [0.0333, 0.1, 1.0, 1.0]).
  head_rewards: absorbing
  reward_scale: [1.0, 1.0, 1.0, 1.0]   # per head (eff, flow, comf, cost), multiplies the reward fed to GAE
  max_grad_norm: 1.0

jepa:
  coef: 1.0                  # lambda_JEPA of Eq. 18
  tau: 0.99                  # Eq. 16's EMA of the target encoder, per minibatch step

updater:                     # NCR-PG (Eq. 3-9) and constraint rectification (Eq. 10)
  max_kl: 0.01               # eps0 of Eq. 3, also the bound of the rectification step (Eq. 10's eta)
  psi1: 1.0                  # weight of the Fisher metric in Eq. 6
  psi2: 0.1                  # pull towards the consensus gradient v0 in Eq. 6
  cg_iters: 10               # conjugate-gradient iterations per solve of (psi1 F + psi2 I)
  cg_damping: 0.1            # F + cg_damping I
  line_search_steps: 10      # backtracking halvings before a step is refused
  # batches the policy step learns from: this epoch's and up to reuse_batches - 1 earlier ones, their
  # advantages from the current critic with V-trace's cut traces and each row weighted by min(1, pi / mu)
  # (docs/method_map.md).  1: the paper, this epoch's batch only.  The critic and the constraint check
  # use this epoch's batch only.
  reuse_batches: 4
  scalarized_cost_weight: 1.0  # algo=dsmop_no_dsrmopo only: its advantage sum_i xi_i A_i - w A_cost
