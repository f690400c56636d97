# @package _global_
# DSMOP-Drive (recipes/merge_dsmop.py): its sections beside the shared ones.  Values the paper gives
# are marked [paper]; the others are this project's choices, with the reason beside them.
algo: dsmop

model:
  action_embed: 32           # DC-JEPA's action encoder
  predictor_hidden: [256]    # DC-JEPA's latent predictor

critic:                      # policy evaluation (Eq. 1-2) + DC-JEPA (Eq. 15-18)
  lr: 1.0e-3                 # [paper]
  k_v: 10                    # K_v passes over the batch per epoch
  minibatch: 256
  gamma: 0.99
  lmbda: 0.95
  cost_lmbda: 0.2            # GAE lambda of the cost head (null: lmbda for every head); 0.2 measured best,
                             # docs/results.md "The cost head's own GAE lambda" (a deviation: the paper has one GAE)
  target_keep: 0.8           # lagged target: phi_targ <- 0.8 phi_targ + 0.2 phi after each pass
  # what the objective heads learn.  absorbing (the default since issue 11's 3-seed study,
  # docs/results.md: +9 / +12 / +6 points of success at lower cost than raw, at every density): the
  # [0, 1] normalized objectives of the utility (docs/environment.md), and a terminal step continues
  # to the horizon at the best per-step reward (1) after a success, the worst (0) after a crash or
  # off-road end, so no head prefers a crash to a success (docs/method_map.md, "Episode ends"; a
  # deviation from the paper).  raw: Eq. 11-13 as they are (the paper; r_flow, r_comf <= 0 per step,
  # so those heads value any early end, a crash included; use reward_scale [0.0333, 0.1, 1, 1]).
  # normalized: the [0, 1] objectives without the absorbing end (every head values dawdling).
  reward_scale: [1.0, 1.0, 1.0, 1.0]   # per head (eff, flow, comf, cost); raw heads: [0.0333, 0.1, 1.0, 1.0]
  head_rewards: absorbing
  max_grad_norm: 1.0
  # batches stage A (the critic, with DC-JEPA) learns from: this epoch's and up to reuse_batches - 1
  # earlier ones (the updater's kept batches), their value targets from the lagged critic with traces
  # cut by min(1, pi / mu) (V-trace's).  1: the paper, this epoch's batch only (a deviation when > 1;
  # docs/method_map.md).  K_v passes over all the rows, so R batches make R x the minibatch steps.
  # Measured (docs/results.md, "The critic on earlier batches too"): 2 and 4 below 1 on success.
  reuse_batches: 1
jepa:
  coef: 1.0                  # lambda_JEPA of Eq. 18
  tau: 0.99                  # Eq. 16 EMA of the target encoder, per minibatch step

updater:                     # NCR-PG (Eq. 3-9) and constraint rectification (Eq. 10)
  max_kl: 0.01               # eps0 of Eq. 3 (TRPO's usual bound)
  # the KL bound of the rectification step (Eq. 10's eta; the paper gives no value).  null: max_kl.
  # dsmop_no_dsrmopo has no rectification and refuses a value.
  rectify_max_kl: null
  psi1: 1.0
  psi2: 0.1                  # pull towards the consensus gradient v0
  cg_iters: 10
  cg_damping: 0.1
  fisher: score              # Eq. 5
  line_search_steps: 10
  # policy steps per batch: 1 (the paper) is one NCR-PG or rectification step per epoch.  > 1 reuses
  # the batch: each further step of the same branch re-linearises at the last accepted point, with
  # importance ratios against the behaviour policy, each within its own KL bound, until one is refused
  # (a deviation when > 1; docs/method_map.md).  Also the ablation w/o DSR-MOPO's natural-gradient step.
  policy_steps: 1
  # the bound on the mean KL from the batch's policy to the one after all its steps; null:
  # policy_steps x the step's bound (max_kl, or rectify_max_kl for a rectification)
  max_total_kl: null
  # batches the policy step learns from: this epoch's and up to reuse_batches - 1 earlier ones, their
  # advantages from the current critic with traces cut by min(1, pi / mu) and each row weighted by its
  # action's min(1, pi / mu) (V-trace's, docs/method_map.md).  1: the paper, this epoch's batch only (a
  # deviation when > 1).  The critic and the constraint check use this epoch's batch only.  4: measured
  # over 3 seeds against 1 by a rule fixed before the runs (docs/results.md, "The policy step on
  # earlier batches too"): higher mean success at every density.
  reuse_batches: 4
  # beta: + beta * grad H (mean policy entropy on the batch) in every objective of both branches,
  # NCR-PG (Eq. 6-9) and rectification (Eq. 10).  0: the paper, no entropy term (a deviation when
  # > 0, docs/method_map.md); the shipped run ended at 0.17-0.30 nats of max 1.61.  NCR-PG only:
  # dsmop_no_dsrmopo's plain natural-gradient step has no entropy term and refuses > 0.
  entropy_coef: 0.0
  # xi_c: > 0 makes each cost head's -f_cost one more objective of NCR-PG's minimax (Eq. 6-9), so an
  # NCR-PG step does not raise the cost to first order; 0: the paper (a deviation when > 0).
  # NCR-PG only: dsmop_no_dsrmopo refuses > 0.
  cost_objective_xi: 0.0
  scalarized_cost_weight: 1.0  # only for dsmop_no_dsrmopo: A = sum xi_i A_i - w A_cost

